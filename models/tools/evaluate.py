"""Evaluate an exported model on held-out data and write its metrics and model card.

    python models/tools/evaluate.py <model> --data DIR [DIR...] [--onnx models/<model>/model.onnx]

Runs the exported ONNX file in onnxruntime (2 intra-op threads) on the validation split
(the last 10 % of each folder, the same split as train.py) and writes
models/<model>/metrics.json and models/<model>/card.md (the card takes train.json and
export.json from the same folder when present).

- demosaic: PSNR (peak 1.0, per image over all bands, averaged), SSIM (Gaussian window
  11, sigma 1.5, data range 1.0, per band, averaged) and mean spectral angle (degrees) of
  the network versus bilinear (per band between its own samples, nearest sample held
  beyond the outermost) and weighted bilinear (Brauers & Aach, tri(d/n) normalised
  convolution) computed here. PPID is computed by the Rust side.
- stereo (stereonet, raft_gray): EPE (px, on valid pixels), bad-1/2/3 (% of valid pixels
  with |error| > 1/2/3 px) of the network versus its input initialisation alone
  (bilinearly upsampled), per initialisation kind (warm: ground truth + small noise, the
  previous frame; offset: ground truth + a constant up to +-48 px + smooth noise; const:
  the mean disparity, a cold start) and per data set (held-out hil-sim pairs, synthetic
  pairs, Middlebury-like synthetic pairs at 368x448 with disparities 0..64).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import nets  # noqa: E402
from export import ort_session  # noqa: E402

MACHINE = "2-core x86_64 CPU, torch 2.15 CPU"

# --------------------------------------------------------------------------------------
# Demosaic metrics and classic baselines


def _lin_matrix(n_out: int, phase: int, period: int) -> np.ndarray:
    """[n_out, count] linear interpolation between a band's samples at phase + period*i,
    nearest sample held beyond the outermost ones (the Rust `bilinear`)."""
    count = (n_out - phase + period - 1) // period
    pos = phase + period * np.arange(count)
    m = np.zeros((n_out, count), np.float64)
    for p in range(n_out):
        f = (p - phase) / period
        if f <= 0:
            m[p, 0] = 1
        elif f >= count - 1:
            m[p, count - 1] = 1
        else:
            i0 = int(np.floor(f))
            a = f - i0
            m[p, i0] += 1 - a
            m[p, i0 + 1] += a
    assert np.allclose(pos[0], phase)
    return m


def bilinear(mosaic: np.ndarray, n: int) -> np.ndarray:
    """mosaic [H,W] -> cube [n*n,H,W] (pattern order)."""
    h, w = mosaic.shape
    out = np.zeros((n * n, h, w), np.float32)
    for b in range(n * n):
        r, c = divmod(b, n)
        s = mosaic[r::n, c::n].astype(np.float64)
        out[b] = _lin_matrix(h, r, n) @ s @ _lin_matrix(w, c, n).T
    return out


def weighted_bilinear(mosaic: np.ndarray, n: int) -> np.ndarray:
    with torch.no_grad():
        return nets.wb_reference(torch.from_numpy(mosaic[None, None].astype(np.float32)), n)[0].numpy()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-20))


def _gauss_win(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM over bands (Wang et al. 2004, Gaussian 11x11 window, valid region)."""
    x = torch.from_numpy(a.astype(np.float64))[:, None]
    y = torch.from_numpy(b.astype(np.float64))[:, None]
    w = _gauss_win()
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mx, my = F.conv2d(x, w), F.conv2d(y, w)
    sxx = F.conv2d(x * x, w) - mx**2
    syy = F.conv2d(y * y, w) - my**2
    sxy = F.conv2d(x * y, w) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return float(s.mean())


def sam_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Mean spectral angle (degrees) over pixels; a, b [B,H,W]."""
    a = a.reshape(a.shape[0], -1).astype(np.float64)
    b = b.reshape(b.shape[0], -1).astype(np.float64)
    num = (a * b).sum(0)
    den = np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0)
    ok = den > 1e-12
    cos = np.clip(num[ok] / den[ok], -1, 1)
    return float(np.degrees(np.arccos(cos)).mean())


def cnn_cube(sess, feeds: dict, n: int) -> np.ndarray:
    """The cube of a demosaicing model [bands, H, W]: its ``cube`` output, or for the parts
    contract (``residual``, ``detail_gate``) the cube made from them as the edge does."""
    names = [o.name for o in sess.get_outputs()]
    if names == ["cube"]:
        return sess.run(["cube"], feeds)[0][0]
    res, gate = sess.run(["residual", "detail_gate"], feeds)
    t = {k: torch.from_numpy(v) for k, v in feeds.items()}
    with torch.no_grad():
        cube = nets.cube_from_parts(t["mosaic"], t["ppi"], torch.from_numpy(res), torch.from_numpy(gate), n)
    return cube[0].numpy()


def eval_demosaic(name: str, onnx_path: str, dirs: list[str], val_every: int = 1) -> dict:
    n = nets.MODELS[name]["n"]
    sess = ort_session(onnx_path)
    inputs = [i.name for i in sess.get_inputs()]
    ds = D.DemosaicData(dirs, need_ppi="ppi" in inputs)
    # PPID where every folder has the edge's PPI (ppi.npy), so all rows score the same patches.
    with_ppid = all(p is not None for p in ds.ppi)
    methods = {"cnn": [], "bilinear": [], "wb": []} | ({"ppid": []} if with_ppid else {})
    t0 = time.time()
    val = ds.val[:: max(1, val_every)]
    for k, i in val:
        mos = np.nan_to_num(np.asarray(ds.mosaic[k][i, 0], np.float32))
        feeds = {"mosaic": mos[None, None]}
        truth = np.asarray(ds.cube[k][i], np.float32)
        outs = {"bilinear": bilinear(mos, n), "wb": weighted_bilinear(mos, n)}
        if with_ppid:
            ppi = np.asarray(ds.ppi[k][i, 0], np.float32)
            feeds["ppi"] = ppi[None, None]
            outs["ppid"] = ppi[None] + weighted_bilinear(mos - ppi, n)
        outs["cnn"] = cnn_cube(sess, {nm: v for nm, v in feeds.items() if nm in inputs}, n)
        for m, o in outs.items():
            methods[m].append((psnr(o, truth), ssim(o, truth), sam_deg(o, truth)))
    res = {}
    for m, v in methods.items():
        v = np.array(v)
        res[m] = {
            "psnr_db": round(float(v[:, 0].mean()), 3),
            "ssim": round(float(v[:, 1].mean()), 5),
            "sam_deg": round(float(v[:, 2].mean()), 4),
        }
    return {
        "split": "validation: last 10 % of each folder"
        + (f", every {val_every}th patch of it" if val_every > 1 else ""),
        "samples": len(val),
        "patch": list(ds.mosaic[0].shape[-2:]),
        "metrics": res,
        "notes": "PSNR peak 1.0 per image over all bands, averaged; SSIM Gaussian 11x11 sigma 1.5 per band on the "
        "valid region, averaged; SAM mean over pixels, degrees. Truth is the noise-free band-integrated cube; the "
        "mosaics carry the simulator's noise at their folder's scale (meta.json noise.scale: 1, 0.3 or 0 for "
        "noise-free), so the network also denoises. PPID is the PPI difference interpolation on the dataset's ppi.npy "
        "(the edge's edge-sensitive PPI of each patch), the Rust ppid method on the patch.",
        "eval_s": round(time.time() - t0, 1),
    }


# --------------------------------------------------------------------------------------
# Stereo metrics


def disp_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> tuple:
    e = np.abs(pred[valid] - gt[valid])
    return float(e.mean()), float((e > 1).mean() * 100), float((e > 2).mean() * 100), float((e > 3).mean() * 100), int(e.size)


def eval_stereo(name: str, onnx_path: str, dirs: list[str], n_synth: int, n_mb: int, seed: int = 7) -> dict:
    r = nets.MODELS[name]["down"]
    sess = ort_session(onnx_path)
    sdata = D.StereoData(dirs) if dirs else None
    groups: dict[str, list[dict]] = {}
    if sdata is not None:
        for k, s in enumerate(sdata.sets):
            g = []
            for i in s["val"]:
                smp = sdata.get(k, i)
                hh, ww = smp["left"].shape
                g.append({q: v[: hh // 8 * 8, : ww // 8 * 8] for q, v in smp.items()})
            groups[s["name"]] = g
    groups["synthetic_128x256"] = [D.synthetic_stereo(seed + 7000, i, 128, 256) for i in range(n_synth)]
    groups["middlebury_like_368x448_d0-64"] = [D.synthetic_stereo(seed + 9000, i, 368, 448, dmax=64.0) for i in range(n_mb)]
    rng = np.random.default_rng(seed)
    res = {}
    t0 = time.time()
    for gname, samples in groups.items():
        res[gname] = {}
        for mode in ("warm", "offset", "const"):
            acc = {"net": [], "init": []}
            for s in samples:
                init = D.make_init(s["disp"], r, rng, mode)
                left = s["left"][None, None].astype(np.float32)
                right = s["right"][None, None].astype(np.float32)
                if name == "stereonet":
                    out = sess.run(["disparity"], {"left": left, "right": right, "disp_init": init[None, None]})[0]
                    pred = out[0, 0]
                else:
                    fi = np.stack([-init, np.zeros_like(init)])[None].astype(np.float32)
                    out = sess.run(["flow"], {"left": left, "right": right, "flow_init": fi})[0]
                    pred = -out[0, 0]
                up = F.interpolate(torch.from_numpy(init)[None, None], scale_factor=r, mode="bilinear", align_corners=False)[0, 0].numpy()
                v = s["valid"] & np.isfinite(s["disp"])
                if v.sum() == 0:
                    continue
                gt = np.nan_to_num(s["disp"])
                acc["net"].append(disp_metrics(pred, gt, v))
                acc["init"].append(disp_metrics(up, gt, v))
            if not acc["net"]:
                continue
            out_m = {}
            for k, v in acc.items():
                a = np.array(v)
                wts = a[:, 4] / a[:, 4].sum()  # pixel-weighted over the group
                out_m[k] = {
                    "epe_px": round(float((a[:, 0] * wts).sum()), 3),
                    "bad1_pct": round(float((a[:, 1] * wts).sum()), 2),
                    "bad2_pct": round(float((a[:, 2] * wts).sum()), 2),
                    "bad3_pct": round(float((a[:, 3] * wts).sum()), 2),
                }
            out_m["pairs"] = len(acc["net"])
            res[gname][mode] = out_m
    return {
        "split": "hil-sim folders: validation = last 10 % of each; synthetic sets drawn with seeds unseen in training",
        "metrics": res,
        "notes": "EPE and bad-k over valid ground-truth pixels, pixel-weighted over each set; 'init' is the input "
        "initialisation alone, bilinearly upsampled. Init kinds: warm = ground truth (block mean) + up to +-3 px "
        "offset + smooth noise (previous frame); offset = ground truth + uniform +-48 px constant + up to 8 px smooth "
        "noise; const = the mean ground-truth disparity +-8 px (cold start).",
        "eval_s": round(time.time() - t0, 1),
    }


# --------------------------------------------------------------------------------------
# Middlebury 2001/2003 pairs (shared/data/stereo/middlebury), grey + tone curves

MIDDLEBURY = [
    ("tsukuba", "im3.png", "im4.png", "disp3.pgm", 16.0),
    ("venus", "im2.png", "im6.png", "disp2.pgm", 8.0),
    ("teddy", "im2.png", "im6.png", "disp2.png", 4.0),
    ("cones", "im2.png", "im6.png", "disp2.png", 4.0),
]


def read_png(path: str) -> np.ndarray:
    """Minimal PNG reader (8-bit grey/RGB/RGBA/grey+alpha, non-interlaced) -> [H,W,C] u8."""
    import struct
    import zlib

    buf = open(path, "rb").read()
    assert buf[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, idat, hdr = 8, b"", None
    while pos < len(buf):
        (ln,) = struct.unpack(">I", buf[pos : pos + 4])
        typ = buf[pos + 4 : pos + 8]
        dat = buf[pos + 8 : pos + 8 + ln]
        pos += 12 + ln
        if typ == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", dat)
        elif typ == b"IDAT":
            idat += dat
        elif typ == b"IEND":
            break
    w, h, depth, ctype, _, _, interlace = hdr
    assert depth == 8 and interlace == 0 and ctype in (0, 2, 4, 6), (path, hdr)
    ch = {0: 1, 2: 3, 4: 2, 6: 4}[ctype]
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * ch)
    out = np.zeros((h, w * ch), np.int32)
    prev = np.zeros(w * ch, np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 255
        else:
            cur = np.zeros_like(line)
            for x in range(w * ch):
                a = cur[x - ch] if x >= ch else 0
                b = prev[x]
                c = prev[x - ch] if x >= ch else 0
                if f == 1:
                    pr = a
                elif f == 3:
                    pr = (a + b) // 2
                else:
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    pr = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                cur[x] = (line[x] + pr) & 255
        out[y] = cur
        prev = cur
    return out.reshape(h, w, ch).astype(np.uint8)


def read_pgm(path: str) -> np.ndarray:
    buf = open(path, "rb").read()
    parts, pos = [], 0
    while len(parts) < 4:
        while buf[pos : pos + 1].isspace():
            pos += 1
        if buf[pos : pos + 1] == b"#":
            while buf[pos : pos + 1] not in (b"\n", b""):
                pos += 1
            continue
        st = pos
        while not buf[pos : pos + 1].isspace():
            pos += 1
        parts.append(buf[st:pos])
    assert parts[0] == b"P5" and int(parts[3]) < 256, path
    w, h = int(parts[1]), int(parts[2])
    return np.frombuffer(buf[pos + 1 : pos + 1 + w * h], np.uint8).reshape(h, w, 1)


def read_image(path: str) -> np.ndarray:
    return read_pgm(path) if path.endswith(".pgm") else read_png(path)


def middlebury_pairs(root: str, seed: int) -> list[dict]:
    """Grey views (mean of the colour channels) with an independent random tone curve per
    view (seeded); ground truth in pixels (0 = unknown)."""
    rng = np.random.default_rng(seed)
    out = []
    for name, li, ri, di, scale in MIDDLEBURY:
        d = os.path.join(root, name)
        if not os.path.isdir(d):
            continue
        views = []
        for f in (li, ri):
            im = read_image(os.path.join(d, f)).astype(np.float32) / 255.0
            views.append(D.tone(im[..., :3].mean(axis=2), rng))
        gt = read_image(os.path.join(d, di))[..., 0].astype(np.float32)
        disp = np.where(gt > 0, gt / scale, np.nan).astype(np.float32)
        out.append({"name": name, "left": views[0], "right": views[1], "disp": disp, "valid": gt > 0})
    return out


def run_stereo(name: str, sess, left: np.ndarray, right: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Disparity (full, low) in input pixels, any size: edge-padded to multiples of 8 and
    cropped; init at the padded low-res size."""
    h, w = left.shape
    H, W = -(-h // 8) * 8, -(-w // 8) * 8
    pad = lambda a: np.pad(a, ((0, H - h), (0, W - w)), mode="edge")[None, None].astype(np.float32)  # noqa: E731
    if name == "stereonet":
        full, low = sess.run(["disparity", "disparity_low"], {"left": pad(left), "right": pad(right), "disp_init": init[None, None]})
        return full[0, 0, :h, :w], low[0, 0]
    fi = np.stack([-init, np.zeros_like(init)])[None].astype(np.float32)
    full, low = sess.run(["flow", "flow_low"], {"left": pad(left), "right": pad(right), "flow_init": fi})
    return -full[0, 0, :h, :w], -low[0, 0]


def eval_middlebury(name: str, onnx_path: str, root: str, seed: int = 11) -> dict:
    r = nets.MODELS[name]["down"]
    sess = ort_session(onnx_path)
    res = {}
    for s in middlebury_pairs(root, seed):
        h, w = s["left"].shape
        H, W = -(-h // 8) * 8, -(-w // 8) * 8
        v = s["valid"]
        gt = np.nan_to_num(s["disp"])
        row = {}
        init = np.full((H // r, W // r), 32.0, np.float32)
        full, low = run_stereo(name, sess, s["left"], s["right"], init)
        row["const32"] = disp_metrics(full, gt, v)[:4]
        full2, _ = run_stereo(name, sess, s["left"], s["right"], low)
        row["const32_then_feedback"] = disp_metrics(full2, gt, v)[:4]
        row["init_only_const32"] = disp_metrics(np.full_like(gt, 32.0), gt, v)[:4]
        res[s["name"]] = {k: dict(zip(("epe_px", "bad1_pct", "bad2_pct", "bad3_pct"), (round(x, 3) for x in vv))) for k, vv in row.items()}
    return {
        "data": root,
        "metrics": res,
        "notes": "Middlebury 2001/2003 (tsukuba, venus, teddy, cones), grey = mean of RGB, an independent random "
        "tone curve per view (seed 11); all pixels with ground truth (occluded ones included). const32: one call "
        "with disp_init = 32 px everywhere (cold start); const32_then_feedback: a second call with the first "
        "call's low-res output as init (as over consecutive frames).",
    }


# --------------------------------------------------------------------------------------
# Model cards

def demosaic_contract(n: int, note: str = "") -> str:
    """The card's I/O table of a committed n x n demosaicing model: inputs ``mosaic`` and
    ``ppi``, the parts contract's outputs ``residual`` and ``detail_gate`` (nets.MODELS)."""
    b = n * n
    rows = f"""| tensor | name | dtype | shape | range / unit |
|---|---|---|---|---|
| input | `mosaic` | float32 | [N, 1, H, W], H and W multiples of {n} | white-referenced reflectance, about 0..1.3 (dark-subtracted, divided by the white reference); no NaN (replace missing samples before) |
| input | `ppi` | float32 | [N, 1, H, W], as `mosaic` | the mosaic's pseudo-panchromatic image, same units: Mihoubi et al. 2017's edge-sensitive estimate (eq. 23-28; `specfuse_core::demosaic::Demosaicer::ppi` with refinement), computed on the same image; the edge computes it beside the network |
| output | `residual` | float32 | [N, {b}, H, W] | the learned residual, reflectance (same scale as the input) |
| output | `detail_gate` | float32 | [N, {b}, H/{n}, W/{n}] | `g * alpha`: per band and pattern cell, the share of the PPI's detail the cube takes (dimensionless) |

The cube (reflectance, [N, {b}, H, W], same scale as the input) is made from the outputs, as
the edge does in one pass (`specfuse_core::demosaic::Demosaicer::gated_detail`; Python:
`nets.cube_from_parts`): `cube_k = WB_k(mosaic) + gate_k * (ppi - WB_k(ppi)) + residual_k`,
with WB the weighted bilinear interpolation of band k's samples (the Rust `wb` method) and
the gate repeated over each {n} x {n} cell. This is exactly the trained network's output
(`golden/cube.npy`; the edge's cube from the golden outputs matches it to 5e-7): the fixed part is
left out of the graph because onnxruntime runs it as a dozen full-size tensors, about a
third of the call (one thread, full frame, `models/tools/ort_profile.py`: VIS 655 -> 461 ms, NIR 781 -> 465 ms). The edge also accepts models that output `cube` itself (the drop-in contract).

Mosaic convention: pixel (0, 0) is band 0; band `row*{n} + col` sits at `(y % {n}, x % {n}) == (row, col)`.
Output bands are in that pattern order (band k = pattern position k), not sorted by
wavelength. N, H and W are dynamic axes{note}."""
    return rows


CONTRACT = {
    "demosaic_vis16": demosaic_contract(4),
    "demosaic_nir25": demosaic_contract(5, note=" (the NIR sensor's 2045 x 1085 is a multiple of 5)"),
    "demosaic_nir25_guided": """| tensor | name | dtype | shape | range / unit |
|---|---|---|---|---|
| input | `mosaic` | float32 | [N, 1, H, W], H and W multiples of 5 | white-referenced reflectance, about 0..1.3 (dark-subtracted, divided by the white reference); no NaN (replace missing samples before) |
| input | `ppi` | float32 | [N, 1, H, W], as `mosaic` | the mosaic's pseudo-panchromatic image, same units: Mihoubi et al. 2017's edge-sensitive estimate (eq. 23-28; `specfuse_core::demosaic::Demosaicer::ppi` with refinement), computed on the same image |
| output | `cube` | float32 | [N, 25, H, W] | reflectance, same scale as the input |

Mosaic convention: pixel (0, 0) is band 0; band `row*5 + col` sits at `(y % 5, x % 5) == (row, col)`.
Output bands are in that pattern order (band k = pattern position k), not sorted by
wavelength. N, H and W are dynamic axes (the NIR sensor's 2045 x 1085 is a multiple of 5).""",
    "stereonet": """| tensor | name | dtype | shape | range / unit |
|---|---|---|---|---|
| input | `left` | float32 | [N, 1, H, W], H and W multiples of 8 | grey, roughly 0..1 (any brightness mapping: normalised in-graph per image to zero mean, unit std) |
| input | `right` | float32 | [N, 1, H, W] | grey, roughly 0..1 (normalised in-graph independently of `left`) |
| input | `disp_init` | float32 | [N, 1, H/4, W/4] | initial disparity, input-resolution pixels (e.g. the previous frame's `disparity_low`, or a constant for a cold start) |
| output | `disparity` | float32 | [N, 1, H, W] | disparity, input-resolution pixels |
| output | `disparity_low` | float32 | [N, 1, H/4, W/4] | disparity, input-resolution pixels (feed back as the next `disp_init`) |

Convention (Middlebury): `left` is the reference view and `x_right = x_left - disparity`
(positive for points in front of infinity on a rectified pair). Cell (i, j) of the H/4 grids
covers input pixels 4i..4i+3 x 4j..4j+3 (centre 4i+1.5). The network searches residuals
of +-16 cells (+-64 input pixels) around `disp_init`; farther errors of the
initialisation are not recovered in one call. N, H and W are dynamic axes.""",
    "raft_gray": """| tensor | name | dtype | shape | range / unit |
|---|---|---|---|---|
| input | `left` | float32 | [N, 1, H, W], H and W multiples of 8 | grey, roughly 0..1 (normalised in-graph per image) |
| input | `right` | float32 | [N, 1, H, W] | grey, roughly 0..1 (normalised in-graph independently) |
| input | `flow_init` | float32 | [N, 2, H/8, W/8] | initial flow (x, y), input-resolution pixels (e.g. the previous `flow_low`; zeros or (-d, 0) for a cold start) |
| output | `flow` | float32 | [N, 2, H, W] | flow (x, y), input-resolution pixels |
| output | `flow_low` | float32 | [N, 2, H/8, W/8] | flow (x, y), input-resolution pixels (feed back as the next `flow_init`) |

Convention: `x_right = x_left + flow_x`, `y_right = y_left + flow_y`; on a rectified pair
`flow_x = -disparity` and `flow_y` is about 0. Cell (i, j) of the H/8 grids covers input
pixels 8i..8i+7 x 8j..8j+7. N, H and W are dynamic axes.""",
}


# The guided variants share one contract.
CONTRACT["demosaic_nir25_guided_ppid"] = CONTRACT["demosaic_nir25_guided"]


def arch_text(name: str, params: int) -> str:
    if name.startswith("demosaic"):
        n = nets.MODELS[name]["n"]
        m = nets.make(name)
        c, blocks = m.m2c.out_channels, len(m.res)
    if name.startswith("demosaic") and isinstance(m, nets.GuidedDetailDemosaic):
        return f"""After Wisotzky et al. (the demosaicking network the paper cites), sized for full sensor
frames on a small CPU (`GuidedDetailDemosaic` in tools/nets.py): two parallel feature branches
at H/{n} x W/{n}, a mosaic-to-cube converter (Conv2d(1, {c}, k={n}, stride {n})) and a ResNet
branch (pixel_unshuffle({n}) of the mosaic and of the PPI -> Conv 3x3 -> {blocks} residual blocks
of {c} channels), feature add, then two transposed convolutions up to full resolution:
ConvTranspose2d({c}, {n*n}, k={n}, stride {n}) straight to the bands, and a per-band (depthwise)
ConvTranspose2d({n*n}, {n*n}, 3, padding 1), so no dense convolution runs at full resolution.
In the exported graph they appear as their exact equivalents (1x1 Conv + DepthToSpace, and a
depthwise Conv with the flipped kernel), which onnxruntime runs several times faster than
ConvTranspose. The paper's 3D spectral refinement CNN is not reproduced.

**Output: `WB(mosaic) + g * alpha * h + residual`.** WB is a fixed weighted bilinear
interpolation (Brauers & Aach: per band, normalised convolution of its samples with the
separable kernel tri(d/{n}), support {2*n-1}; in training computed polyphase at H/{n} x W/{n} as a
fixed grouped 3x3 Conv, then DepthToSpace; equal to the Rust `wb` method). The exported graph
stops at `residual` and `detail_gate = g * alpha` (the I/O contract above); this fixed sum
is the edge's. The second input `ppi`
is the mosaic's pseudo-panchromatic image, Mihoubi et al. 2017's edge-sensitive estimate,
which the edge computes on the CPU beside the network (`specfuse_core::demosaic::Demosaicer::ppi`,
the classic PPID's own code). `h = ppi - WB(ppi)` is the PPI's detail that each band's
sampling misses: `WB(mosaic) + h` is PPID exactly. `alpha` in (0, 1) per band and pattern
cell comes from the features (1x1 Conv, sigmoid, repeated over the cell), `g` is a learned
per-band gain: the network takes the PPI's detail where the mosaic is clean and textured and
leaves it where the raw samples' noise, which the PPI hands to every band, dominates. The
residual is the transposed convolutions' output. With `g` and the PPI's head channels at
zero the network is a `DemosaicLight` (the architecture before), which is how it was seeded.
{params:,} trainable parameters."""
    if name.startswith("demosaic") and "ppi" in nets.MODELS[name]["inputs"]:
        if m.alpha is not None:
            base = """The base is `WB(mosaic) + alpha * h`, `alpha` in (0, 1) per band and pattern cell from the
features (1x1 Conv, sigmoid, repeated over the cell): PPID where the PPI is reliable,
weighted bilinear where the raw samples' noise (which PPID passes on in full) dominates."""
        else:
            base = """The base is PPID itself, `WB(mosaic) + h`: with the last layer zero (untrained) the
network is exactly the Rust `ppid`."""
        return f"""After Wisotzky et al. (the demosaicking network the paper cites), sized for full sensor
frames on a small CPU (`GuidedDemosaic` in tools/nets.py): two parallel feature branches at
H/{n} x W/{n}, a mosaic-to-cube converter (Conv2d(1, {c}, k={n}, stride {n})) and a ResNet branch
(pixel_unshuffle({n}) of the mosaic and of the PPI -> Conv 3x3 -> {blocks} residual blocks of {c}
channels), feature add, then two transposed convolutions up to full resolution:
ConvTranspose2d({c}, {n*n}, k={n}, stride {n}) straight to the bands, and a per-band (depthwise)
ConvTranspose2d({n*n}, {n*n}, 3, padding 1), so no dense convolution runs at full resolution.
In the exported graph they appear as their exact equivalents (1x1 Conv + DepthToSpace, and a
depthwise Conv with the flipped kernel), which onnxruntime runs several times faster than
ConvTranspose. The paper's 3D spectral refinement CNN is not reproduced.

**The network predicts a residual on top of a fixed blend of two classic methods that it
steers.** The second input `ppi` is the mosaic's pseudo-panchromatic image, Mihoubi et
al. 2017's edge-sensitive estimate, which the edge computes on the CPU beside the network
(`specfuse_core::demosaic::Demosaicer::ppi`, the classic PPID's own code). PPID is linear:
`ppi + WB(mosaic - ppi) = WB(mosaic) + h` with `h = ppi - WB(ppi)`, the PPI's detail that
each band's sampling misses; WB is weighted bilinear interpolation (Brauers & Aach: per
band, normalised convolution of its samples with the separable kernel tri(d/{n}), support
{2*n-1}, computed polyphase at H/{n} x W/{n} as a fixed grouped 3x3 Conv, then DepthToSpace).
{base}
{params:,} trainable parameters."""
    if name.startswith("demosaic"):
        return f"""After Wisotzky et al. (the demosaicking network the paper cites), sized for full sensor
frames on a small CPU (`DemosaicLight` in tools/nets.py): two parallel feature branches at
H/{n} x W/{n}, a mosaic-to-cube converter (Conv2d(1, {c}, k={n}, stride {n})) and a ResNet branch
(pixel_unshuffle({n}) -> Conv 3x3 -> {blocks} residual blocks of {c} channels), feature add, then
two transposed convolutions up to full resolution: ConvTranspose2d({c}, {n*n}, k={n}, stride {n})
straight to the bands, and a per-band (depthwise) ConvTranspose2d({n*n}, {n*n}, 3, padding 1),
so no dense convolution runs at full resolution. In the exported graph they appear as their
exact equivalents (1x1 Conv + DepthToSpace, and a depthwise Conv with the flipped kernel),
which onnxruntime runs several times faster than ConvTranspose. The paper's 3D spectral
refinement CNN is not reproduced.

**The network predicts a residual on top of a fixed, non-trainable, in-graph weighted
bilinear interpolation** (Brauers & Aach: per band, normalised convolution of its samples
with the separable kernel tri(d/{n}), support {2*n-1}; the denominator is the same filter of
the sample mask computed in-graph, so image borders are right). It is computed
polyphase at H/{n} x W/{n} (a fixed grouped 3x3 Conv, then DepthToSpace), identical to
placing the samples sparsely and filtering at full resolution, and equal to the Rust
`wb` method on a complete mosaic. With the last layer zero-initialised the untrained
network is exactly weighted bilinear. {params:,} trainable parameters."""
    if name == "stereonet":
        return f"""Compact rectified stereo network with a warm start (this project's design, not from the
paper). Each view is normalised in-graph (per-image mean/std: the two views are
cross-spectral and need not share a brightness mapping); a shared encoder (Conv 5x5 s2
16ch, Conv 3x3 s2 32ch, 2 residual blocks, the second dilated) gives 32-channel features at
1/4 resolution. Cost volume: correlation of left features with right features at
`x - disp_init/4 - k`, k = -16..16 cells (+-64 input pixels), with linear interpolation
along the row (one Gather of channel vectors at integer columns, then blending of the
integer-column correlations: exact, no GridSample). Cost filtering (3 convs on [cost,
left features]) -> softmax -> soft-argmin residual; refinement (3 convs on [left features,
right features warped at the new disparity, residual, peakedness]) -> `disparity_low`;
convex upsampling x4 (RAFT-style 3x3 softmax masks) -> `disparity`. {params:,} parameters.
Softmax is written as Exp/ReduceSum (onnxruntime's Softmax over axis 1 transposes and is
slow)."""
    return f"""RAFT-small (Teed & Deng 2020) adapted to grey input, written here after the reference
implementation (torchvision is not a dependency): feature encoder (SmallEncoder, bottleneck
blocks 32-64-96, instance norm, 128-d at 1/8) shared by both views, context encoder (same,
no norm, 96 hidden + 64 context), all-pairs correlation (1/sqrt(128)) with a 4-level
average-pooled pyramid, lookup radius 3 (GridSample, align_corners=True, zeros outside),
SmallUpdateBlock (motion encoder, ConvGRU 96, flow head), 2 unrolled iterations from
`flow_init`, bilinear x8 upsampling (RAFT-small has no convex mask). Inputs normalised
in-graph per image (mean/std). {params:,} parameters. The all-pairs correlation is
O((HW/64)^2): 303 MB at 544x1024."""


def dataset_command(meta: dict, out: str) -> str | None:
    """The `hil-sim dataset` command line that wrote a folder, from its meta.json."""
    if not meta or "kind" not in meta or "seed" not in meta:
        return None
    if meta["kind"] == "demosaic":
        return (
            f"hil-sim dataset --kind demosaic --sensor {meta['sensor']} --count {meta['count']} "
            f"--patch {meta['patch']} --seed {meta['seed']}"
            + (f" --noise-scale {meta['noise']['scale']}" if meta.get("noise", {}).get("scale", 1.0) != 1.0 else "")
            + (f" --retexture {meta['retexture']:g}" if meta.get("retexture", 0) else "")
            + (f" --random-spectra {meta['random_spectra']:g}" if meta.get("random_spectra", 0) else "")
            + (f" --single-spectrum {meta['single_spectrum']:g}" if meta.get("single_spectrum", 0) else "")
            + (f" --uncorrected-illumination {meta['uncorrected_illumination']:g}" if meta.get("uncorrected_illumination", 0) else "")
            + "".join(f" --from-cube R/{src['file']}" for src in meta.get("sources", []))
            + (" --allow-partial-coverage" if any(src.get("partial_coverage") for src in meta.get("sources", [])) else "")
            + f" --out D/{out}"
        )
    c = (
        f"hil-sim dataset --kind stereo --count {meta['count']} --size {meta['size'][0]}x{meta['size'][1]} "
        f"--scale {meta['scale']} --seed {meta['seed']}"
    )
    if meta.get("tone_curves"):
        c += " --tone-curves"
    if meta.get("right_offset") not in (None, "none"):
        c += f" --right-offset {meta['right_offset']}"
    return c + f" --out D/{out}"


def data_text(name: str, tr: dict | None) -> str:
    metas = [d.get("meta") or {} for d in (tr or {}).get("data", [])]

    def uses(key: str) -> bool:
        """Whether any training set's meta.json sets `key` (a dataset option)."""
        return any(m.get(key) for m in metas)

    cmds = []
    for d in (tr or {}).get("data", []):
        c = dataset_command(d.get("meta", {}), os.path.basename(os.path.normpath(d["dir"])))
        if c:
            cmds.append(c)
    if cmds:
        cmd = "\n".join(cmds)
    elif name == "demosaic_vis16":
        cmd = "hil-sim dataset --kind demosaic --sensor vis --count 2000 --patch 64 --seed 1 --out D/demosaic_vis"
    elif name == "demosaic_nir25":
        cmd = "hil-sim dataset --kind demosaic --sensor nir --count 2000 --patch 65 --seed 2 --out D/demosaic_nir"
    else:
        cmd = (
            "hil-sim dataset --kind stereo --count 400 --size 256x320 --scale 2 --seed 1 --tone-curves --right-offset min --out D/stereo_s2_min\n"
            "hil-sim dataset --kind stereo --count 400 --size 256x320 --scale 2 --seed 1 --tone-curves --out D/stereo_s2"
        )
    s = f"```sh\n{cmd}\n```\n\n"
    if name.startswith("demosaic"):
        s += (
            "Patches of simulated scenes (white-referenced mosaic with the simulator's noise model, "
            "noise-free band-integrated cube as the target). No flips or other augmentation (they would change the "
            "pattern phase). Loss: Charbonnier (L1-like, eps 1e-3) on the cube. Validation: the last 10 % of the "
            "folder."
        )
        if uses("retexture"):
            s += (
                " The `--retexture` sets replace each render's scene by sharp-edged mixtures of its own spectra "
                "with detail down to the pixel scale (hil_sim::dataset::retexture): the built-in scenes are smooth "
                "at the sensor's pixel scale, and a network trained on them alone smoothed away the detail of real "
                "airborne scenes (README, Networks)."
            )
        if uses("random_spectra"):
            s += (
                " In the `--random-spectra` sets each endmember is, with that chance, re-shaped by a random smooth "
                "modulation and, at even odds, an edge like vegetation's red edge (hil_sim::dataset::reshape_spectrum), "
                "so that the network cannot lean on the simulator's few reflectance spectra; in the "
                "`--single-spectrum` sets that share of the renders is one such spectrum under a strong pixel-scale "
                "shading (spectrally uniform texture)."
            )
        if uses("uncorrected_illumination"):
            s += (
                " In the `--uncorrected-illumination` sets that share of the renders is seen under an illumination "
                "the white reference did not remove (hil_sim::dataset::uncorrected_illumination: a random smooth "
                "spectrum with the atmosphere's O2 and H2O absorption bands, as in at-sensor radiance), so that the "
                "network does not rely on white-referenced spectral shapes."
            )
        if uses("sources"):
            s += (
                " The `--from-cube` sets are cut from real hyperspectral cubes instead of renders "
                "(hil_sim::dataset::demosaic_set_from_cubes: band-integrated for the sensor, the 99.9th percentile "
                "scaled to 1, windows of finite pixels under one of the 8 dihedral transforms, the renders' gain and "
                "noise; R is the folder `specfuse_e2e::hyperview_cubes` writes them to, `.cache/bench/real`): real "
                "spatial and spectral statistics, which the simulator's scenes lack."
            )
    else:
        crop = ((tr or {}).get("data_info") or {}).get("crop", "128x256")
        s += (
            f"Training mixes the hil-sim pairs (random {crop} crops, per-view tone curves from the paper's set "
            "y=x, sqrt(x), 1-sqrt(1-x), x^2, x^4, 1-(1-x)^2, 1-(1-x)^4, log2(x+1), 1-log2(2-x) applied "
            "independently to each view, noise, vertical flips of both views) with about 50 % procedural "
            "synthetic pairs (models/tools/data.py: textured layers - value noise, stripes, blobs, nearly flat "
            "walls - at piecewise planar disparities with occlusions, each view with its own spectral mix, tone "
            "curve, gain and noise; disparities 0..96). Initialisations are drawn from the ground truth: 30 % "
            "warm (+-3 px plus smooth noise), 45 % offset (+-48 px constant plus up to 8 px smooth noise), 25 % "
            "constant mean disparity (cold start). `stereo_s2_min` is `stereo_s2` with the right crop shifted "
            "(`--right-offset min`) so that most matches lie inside the crop. Beyond the validation split scored "
            "below, `specfuse-edge eval disparity` scores the network on held-out simulated pairs (seed 77) and on "
            "Middlebury with tone curves (the README's Networks section; `cargo xtask bench-nn`). "
        )
        if name == "stereonet":
            s += "Loss: smooth L1 on valid pixels of `disparity` + 0.5 x `disparity_low` + 0.3 x the pre-refinement low-res disparity."
        else:
            s += "Loss: smooth L1 on valid pixels of the upsampled flow of both iterations (weights 0.8, 1), flow = (-disparity, 0)."
    if tr:
        cpu = tr.get("cpu_s")
        clock = tr.get("clock", "wall")
        if tr.get("init"):
            s += f"\n\nFine-tuned from {tr['init']}"
            s += (
                " (`cargo xtask train` runs two stages: from scratch on the sets without `--retexture`, then this "
                "fine-tuning; `--from-committed` only the second)."
                if name.startswith("demosaic")
                else "."
            )
        s += (
            f"\n\nSeed {tr['seed']}; {tr['steps']} steps of batch {tr['batch']} in {tr['wall_s'] / 60:.1f} min "
            f"wall time" + (f" ({cpu / 60:.1f} CPU-minutes)" if cpu else "") + f" on a {tr['machine']} (AdamW, lr "
            f"{tr['lr']}, warm-up then cosine decay over the budget; the best validation checkpoint was at step "
            f"{tr['best'].get('step')}). "
        )
        if clock == "cpu":
            s += (
                f"The budget of {tr['minutes_budget']:g} min was counted in CPU time / 2 (the wall time of an idle "
                "2-core machine), so that other jobs on the machine do not shorten the training; the wall time "
                "above is longer where the training did not keep both cores busy."
            )
        else:
            s += (
                f"The budget of {tr['minutes_budget']:g} min was wall time; other jobs shared the machine, so the "
                "step count is lower than an idle machine gives."
            )
    return s


def metrics_text(name: str, m: dict) -> str:
    if name.startswith("demosaic"):
        rows = ["| method | PSNR (dB) | SSIM | SAM (deg) |", "|---|---|---|---|"]
        label = {"cnn": "this network", "ppid": "PPID", "bilinear": "bilinear", "wb": "weighted bilinear"}
        for k in (k for k in ("cnn", "ppid", "wb", "bilinear") if k in m["metrics"]):
            v = m["metrics"][k]
            rows.append(f"| {label[k]} | {v['psnr_db']:.2f} | {v['ssim']:.4f} | {v['sam_deg']:.3f} |")
        return f"{m['samples']} held-out patches of {m['patch'][0]}x{m['patch'][1]} ({m['split']}).\n\n" + "\n".join(rows) + "\n\n" + m["notes"]
    rows = ["| set | init | pairs | EPE net / init (px) | bad-1 net / init (%) | bad-2 net / init (%) | bad-3 net / init (%) |",
            "|---|---|---|---|---|---|---|"]
    for g, per in m["metrics"].items():
        for mode, v in per.items():
            a, b = v["net"], v["init"]
            rows.append(
                f"| {g} | {mode} | {v['pairs']} | {a['epe_px']:.2f} / {b['epe_px']:.2f} | {a['bad1_pct']:.1f} / {b['bad1_pct']:.1f} "
                f"| {a['bad2_pct']:.1f} / {b['bad2_pct']:.1f} | {a['bad3_pct']:.1f} / {b['bad3_pct']:.1f} |"
            )
    s = "\n".join(rows) + "\n\n" + m["notes"]
    if "middlebury" in m:
        mb = m["middlebury"]
        rows = ["| pair | one call, init 32 px: EPE / bad-1 / bad-3 | + one feedback call: EPE / bad-1 / bad-3 | init only: EPE / bad-3 |",
                "|---|---|---|---|"]
        for pair, v in mb["metrics"].items():
            a, b, c = v["const32"], v["const32_then_feedback"], v["init_only_const32"]
            rows.append(
                f"| {pair} | {a['epe_px']:.2f} / {a['bad1_pct']:.1f} % / {a['bad3_pct']:.1f} % "
                f"| {b['epe_px']:.2f} / {b['bad1_pct']:.1f} % / {b['bad3_pct']:.1f} % | {c['epe_px']:.2f} / {c['bad3_pct']:.1f} % |"
            )
        s += "\n\nReal photographs (never seen in training):\n\n" + "\n".join(rows) + "\n\n" + mb["notes"]
    return s


LIMITS = {
    "demosaic": """- **Not the paper's weights**: trained here from scratch, briefly, on a 2-core CPU.
- Trained on simulator data (hil-sim's spectral scenes and sensor model) and, in the
  fine-tuning, patches of two real airborne cubes (HYPERVIEW) through the same sensor
  model; scored on one held-out real airborne scene (AVIRIS Indian Pines, "Against PPID");
  **not validated on real camera data**. Real mosaics have crosstalk, vignetting, dead
  pixels and noise statistics the simulator may not match.
- Input must be finite: saturated or dead samples (NaN from radiometry) must be filled
  before (e.g. by the `wb` method), or the output around them is undefined.
- The network also denoises (its target is the noise-free cube); at other noise levels or
  white levels than the simulator's it may smooth or leave noise.""",
    "stereonet": """- Not from the paper (the paper uses RAFT, see raft_gray); trained here from scratch,
  for 60 minutes counted in CPU time / 2 (120 CPU-minutes) on a 2-core CPU.
- Trained only on simulator pairs and procedural synthetic pairs; **not validated on real
  camera data**. The Middlebury photographs above (grey, tone-curved) are its only real
  images, for evaluation, never for training.
- Given an already accurate initialisation (the "warm" rows: ground truth + a few px) it
  can lose accuracy at sharp depth edges (it smooths at 1/4 resolution): on the
  Middlebury-like synthetic set its EPE is above the init's, on the other synthetic set
  equal to it. In use the warm init is its own previous output.
  The edge's `stereonet` method (`stereonet-raw` is this network alone) gives back the
  sub-pixel accuracy: the classic |ZNCC| search's finest level from the network's field
  (one pass on a single pair; in the pipeline one at the network's level where that is
  coarser, then two at the finest, the second from the first's fit and searching +-4),
  whose local fits replace it where matches surround a pixel (README, Networks). On
  full-scale 544x1024 simulated pairs, run with its refinement at half their size
  (`specfuse-edge disparity --net-scale 2`), it was the most accurate method there: 0.29 px
  on the pixels every method matched against 0.44 for the classic search (README,
  Networks). In the pipeline (`cargo xtask bench-pipeline`, 3 frames per scene), on the
  pixels both trust, `stereonet` beats the classic search on tissue (EPE 0.303-0.327 against
  0.319-0.348 px) and ties on the ColorChecker (0.0468 / 0.0699 / 0.0792 against 0.0477 /
  0.0697 / 0.0812); with the network at 512x272, tissue 0.320-0.333 against 0.327-0.350 and
  ColorChecker 0.0446 / 0.0691 / 0.0777 against 0.0478 / 0.0697 / 0.0811 (the second frame
  narrowly). The network alone is behind the classic search in the pipeline (tissue
  0.438-0.448 against 0.331-0.363 px on the same pixels; on the ColorChecker's flat patches
  0.82-0.83 against 0.05-0.08). Where the refinement's matches lie on one side only (at the
  ColorChecker's left and right borders) the pipeline does not trust the network's value.
- The search covers +-64 input pixels around `disp_init` per call: a cold start needs a
  constant init within that range of the scene (e.g. the mean disparity of the working
  distance), or iterate by feeding `disparity_low` back.
- No occlusion or confidence output: occluded pixels get an interpolated disparity. The
  edge's `specfuse-edge disparity` therefore checks its map left-right at 1 px by default
  (`--dense` for the map as it comes).
- Trained with increasing tone curves only (the paper's augmentation): where one view's
  contrast is inverted against the other's it is less accurate. On a textured plane
  shifted by 13.3 px with the other view `0.9 - 0.8 x` of the reference's brightness (the
  network at 1/2), its median error was 0.80 px against 0.28 px with `sqrt(x)`; refined,
  0.045 px, as the classic search (0.049 px: both match |ZNCC|;
  `edge/nn/tests/net_disparity.rs`). The 25-minute model before it failed there (6.1 px
  refined).
- H and W must be multiples of 8 (pad, e.g. by edge replication, and crop the output).""",
    "raft_gray": """- **Not the paper's weights** (the paper trains on FlyingThings3D / Sintel); trained here from
  scratch for 60 minutes on a 2-core CPU on simulator and synthetic pairs only (35,423
  steps of batch 2 at 96x192), far from RAFT's usual schedule (100k+ steps on a GPU). It
  improves the EPE of every initialisation of every set above, warm starts included, but
  on the Middlebury-like pairs a warm start keeps a few more pixels off by over 3 px
  (bad-3 11.6 against 10.5 %). On the simulated cross-spectral pairs it stays behind
  stereonet (on Middlebury's photographs it is now close to or ahead of it; README,
  Networks): **stereonet is the disparity network for this rig**; raft_gray needs a real training run (GPU,
  FlyingThings-scale data). History: 143 steps (6 CPU-minutes) failed a cold start on
  Middlebury (tsukuba EPE 22.5 px); 9,110 steps (25 minutes, 2026-12-22) reached 1.13 px
  there but made warm starts of the synthetic and Middlebury-like pairs worse (EPE 2.36 and
  2.46 against 2.10 and 1.74 px); this run (60 minutes, 2026-12-24): 0.94 px, and 1.58 and
  1.48 px.
- **Not validated on real camera data.**
- 2D flow although the pairs are rectified (as in the paper); flow_y is learned to stay near 0.
- The all-pairs correlation grows with (H*W)^2: 303 MB and most of the run time at 544x1024.
- H and W must be multiples of 8; below 128 the coarsest correlation level (H/64) is a
  single cell (finite, but uninformative).""",
}


def ir_version(path: str) -> str:
    """The ONNX file's IR version (the project loads <= 10)."""
    try:
        import onnx

        return str(onnx.load(path, load_external_data=False).ir_version)
    except Exception as e:  # noqa: BLE001 - the card still names the limit
        return f"<= 10 (not read: {e})"


# The tables of `specfuse-edge eval disparity --table-out` that `cargo xtask bench-nn` writes.
COMPARISONS = [
    ("disparity_simulated.md", "Held-out simulated cross-spectral pairs (24 crops 256x320 at 1/2 scale, seed 77)"),
    ("disparity_middlebury.md", "Middlebury 2001/2003 with a random tone curve per view and channel (seed 1), OpenCV SGBM beside"),
    ("disparity_544x1024.md", "Held-out 544x1024 pairs at full scale (8 pairs, seed 78), every method also at 1/2"),
]


def against_classic(name: str) -> list[str]:
    """The card's section against the classic methods: the committed eval tables, as written."""
    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "comparisons")
    lines = [
        "## Against the classic methods",
        "",
        "`specfuse-edge eval disparity` runs the edge's methods on the same pairs: `classic` (the pipeline's "
        "coarse-to-fine |ZNCC| search), `stereonet-raw` (this folder's network as it comes when the card is "
        "stereonet's), `stereonet` (the network refined by the classic search's finest level), `raft` (raft_gray), "
        "each also with a 1 px left-right check, and OpenCV SGBM where scored. Rows as the command wrote them "
        "(models/comparisons/, from `cargo xtask bench-nn`):",
        "",
    ]
    found = False
    for file, title in COMPARISONS:
        p = os.path.join(folder, file)
        if os.path.exists(p):
            found = True
            lines += [f"### {title}", "", open(p).read().strip(), ""]
    if not found:
        lines += ["(No table in models/comparisons/: run `cargo xtask bench-nn`.)", ""]
    return lines


def write_card(name: str, out_dir: str, metrics: dict) -> None:
    def load(p):
        p = os.path.join(out_dir, p)
        return json.load(open(p)) if os.path.exists(p) else None

    tr = load("train.json")
    ex = load("export.json")
    params = nets.n_params(nets.make(name))
    title = {
        "demosaic_vis16": "demosaic_vis16: CNN demosaicing of the VIS 4x4 mosaic (16 bands)",
        "demosaic_nir25": "demosaic_nir25: CNN demosaicing of the NIR 5x5 mosaic (25 bands)",
        "demosaic_nir25_guided": "demosaic_nir25_guided: CNN demosaicing of the NIR 5x5 mosaic, guided by its PPI (experimental)",
        "demosaic_nir25_guided_ppid": "demosaic_nir25_guided_ppid: CNN demosaicing of the NIR 5x5 mosaic, residual over PPID (experimental)",
        "stereonet": "stereonet: compact rectified stereo network with a warm start",
        "raft_gray": "raft_gray: RAFT-small for grey images, 2 iterations from an initial flow",
    }[name]
    lines = [f"# {title}", "", f"File: `model.onnx`. Licence: Apache-2.0 (same as the project).", ""]
    lines += ["## I/O contract", "", CONTRACT[name], ""]
    if ex:
        lines += [
            "## Format",
            "",
            f"ONNX opset {ex['opset']}, IR version {ir_version(os.path.join(out_dir, 'model.onnx'))}, exported with {ex['exporter']} from torch "
            f"{ex['torch']}; checked with onnx.checker and loaded by onnxruntime {ex['onnxruntime']}. "
            f"Golden tensors in `golden/` ({', '.join(f'`{k}` {v}' for k, v in ex['shapes'].items())}): "
            f"the exported model's onnxruntime output; |onnxruntime - torch| max {ex['golden_max_abs_diff']:.2g}"
            + ("; `cube.npy` is the whole network's torch output on the same inputs." if nets.MODELS[name].get("parts") else "."),
            "",
            f"onnxruntime CPU time at {ex['ort_ms']['size']} (2 intra-op threads, {MACHINE}): median "
            f"{ex['ort_ms']['median']:.0f} ms, min {ex['ort_ms']['min']:.0f} ms (other jobs shared the machine; "
            f"the minimum is the better estimate)."
            + (
                f" With 1 intra-op thread: min {ex['ort_ms_1thread']['min']:.0f} ms ({ex['ort_ms_1thread']['note']})."
                if "ort_ms_1thread" in ex
                else ""
            ),
            "",
        ]
    lines += ["## Architecture", "", arch_text(name, params), ""]
    lines += ["## Training data", "", data_text(name, tr), ""]
    lines += ["## Metrics (held-out data, the exported model in onnxruntime)", "", metrics_text(name, metrics), ""]
    if not name.startswith("demosaic"):
        lines += against_classic(name)
    lines += ["## Limitations", "", LIMITS["demosaic" if name.startswith("demosaic") else name], ""]
    lines += [
        "## Retrain",
        "",
        f"`cargo xtask train {name}` (creates `.cache/train-venv` from `models/tools/requirements.txt`, "
        "the datasets in `.cache/datasets/`, then runs train.py, export.py and evaluate.py). torch is "
        "developer-only; CI never installs it.",
        "",
    ]
    # Sections written by hand after "Retrain" (the demosaicing cards' "Against PPID": its
    # scenes are scored by the edge, not here) are kept.
    card = os.path.join(out_dir, "card.md")
    kept = ""
    if os.path.exists(card):
        old = open(card).read()
        if "\n## Retrain\n" in old:
            rest = old.split("\n## Retrain\n", 1)[1]
            if "\n## " in rest:
                kept = rest[rest.index("\n## ") + 1 :]
    text = "\n".join(lines)
    if kept:
        text = text.rstrip("\n") + "\n\n" + kept
    with open(card, "w") as f:
        f.write(text)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", choices=sorted(nets.MODELS))
    ap.add_argument("--data", nargs="*", default=[])
    ap.add_argument("--out", default=None, help="model folder (default models/<model>)")
    ap.add_argument("--onnx", default=None)
    ap.add_argument("--synth", type=int, default=24, help="synthetic stereo pairs")
    ap.add_argument("--mb", type=int, default=8, help="Middlebury-like synthetic pairs")
    ap.add_argument("--middlebury", default=None, help="Middlebury folder (default shared/data/stereo/middlebury)")
    ap.add_argument("--val-every", type=int, default=1, help="demosaic: score every Nth validation patch (time)")
    ap.add_argument("--no-card", action="store_true")
    ap.add_argument("--card-only", action="store_true", help="rewrite card.md from the existing metrics.json")
    a = ap.parse_args()
    torch.set_num_threads(2)
    here = os.path.dirname(os.path.abspath(__file__))
    out = a.out or os.path.join(here, "..", a.model)
    onnx_path = a.onnx or os.path.join(out, "model.onnx")
    exp = os.path.join(out, "export.json")
    if a.card_only:
        # The timing is export.py's (the exported graph's): refresh it with the card.
        m = json.load(open(os.path.join(out, "metrics.json")))
        if os.path.exists(exp):
            m["onnxruntime_ms"] = json.load(open(exp))["ort_ms"]
            with open(os.path.join(out, "metrics.json"), "w") as f:
                json.dump(m, f, indent=1)
        write_card(a.model, out, m)
        return
    if a.model.startswith("demosaic"):
        m = eval_demosaic(a.model, onnx_path, a.data, a.val_every)
    else:
        m = eval_stereo(a.model, onnx_path, a.data, a.synth, a.mb)
        mb = a.middlebury or os.path.join(here, "..", "..", "..", "shared", "data", "stereo", "middlebury")
        if os.path.isdir(mb):
            m["middlebury"] = eval_middlebury(a.model, onnx_path, os.path.normpath(mb))
    m["model"] = a.model
    m["data"] = a.data
    m["machine"] = MACHINE
    trp = os.path.join(out, "train.json")
    if os.path.exists(trp):
        tr = json.load(open(trp))
        m["training"] = {k: tr.get(k) for k in ("seed", "wall_s", "cpu_s", "clock", "steps", "batch", "machine", "minutes_budget")}
        m["training"]["data"] = [d["dir"] for d in tr["data"]]
    if os.path.exists(exp):
        m["onnxruntime_ms"] = json.load(open(exp))["ort_ms"]
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(m, f, indent=1)
    print(json.dumps(m["metrics"], indent=1))
    if "middlebury" in m:
        print(json.dumps(m["middlebury"]["metrics"], indent=1))
    if not a.no_card:
        write_card(a.model, out, m)


if __name__ == "__main__":
    main()
