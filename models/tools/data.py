"""Training data for specfuse's networks: the `hil-sim dataset` folders, a procedural
synthetic stereo generator, tone curves and warm-start initialisations. numpy + torch;
every random draw comes from a seeded numpy Generator (deterministic order).

Dataset folders (written by `hil-sim dataset`):

- demosaic: ``mosaic.npy`` f32 [N,1,P,P], ``cube.npy`` f32 [N,B,P,P], ``meta.json``
- stereo: ``left.npy``, ``right.npy`` f32 [N,1,H,W], ``disp.npy`` f32 [N,1,H,W] (NaN where
  invalid; x_right = x_left - disp), ``valid.npy`` u8 [N,1,H,W], ``occlusion.npy`` u8
  [N,1,H,W] (0 visible in the right view, 1 occluded there, 2 outside its image, 3 no ground
  truth; meta.json's ``occlusion.legend``), ``meta.json``

The last 10 % of each folder is the validation split (``split(n)``).
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

VAL_FRAC = 0.1


def split(n: int) -> tuple[range, range]:
    """Train and validation indices: the last 10 % (at least 1) is validation."""
    nv = max(1, int(round(n * VAL_FRAC)))
    return range(0, n - nv), range(n - nv, n)


def load_meta(d: str) -> dict:
    p = os.path.join(d, "meta.json")
    if os.path.exists(p):
        with open(p) as f:
            return json.load(f)
    return {}


# --------------------------------------------------------------------------------------
# Demosaic


class DemosaicData:
    """Mosaic patches, their guide (the edge's pseudo-panchromatic image, ``ppi.npy``,
    which folders written before it existed lack) and the ground-truth cubes of
    ``hil-sim dataset --kind demosaic`` folders. ``need_ppi``: refuse folders without it."""

    def __init__(self, dirs: list[str], need_ppi: bool = False):
        self.mosaic = []
        self.ppi = []
        self.cube = []
        for d in dirs:
            p = os.path.join(d, "ppi.npy")
            if need_ppi and not os.path.exists(p):
                raise SystemExit(f"{d}: no ppi.npy (hil-sim dataset writes it since the guided CNNs); regenerate the folder")
            self.mosaic.append(np.load(os.path.join(d, "mosaic.npy"), mmap_mode="r"))
            self.ppi.append(np.load(p, mmap_mode="r") if os.path.exists(p) else None)
            self.cube.append(np.load(os.path.join(d, "cube.npy"), mmap_mode="r"))
        self.train = []
        self.val = []
        for k, m in enumerate(self.mosaic):
            tr, va = split(m.shape[0])
            self.train += [(k, i) for i in tr]
            self.val += [(k, i) for i in va]

    def batch(self, items) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """(mosaic, ppi, cube) tensors of the patches ``items`` ((folder, index) pairs);
        ppi is None when a folder of them has none."""

        def stack(arrs):
            a = np.stack([np.asarray(arrs[k][i]) for k, i in items]).astype(np.float32)
            return torch.from_numpy(np.nan_to_num(a))

        has_ppi = all(self.ppi[k] is not None for k, _ in items)
        return stack(self.mosaic), stack(self.ppi) if has_ppi else None, stack(self.cube)


def synthetic_demosaic(n: int, count: int, p: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random smooth spectra times textures (development stand-in for hil-sim data)."""
    rng = np.random.default_rng(seed)
    b = n * n
    cubes = np.zeros((count, b, p, p), np.float32)
    for i in range(count):
        t = fractal_noise(rng, p, p, octaves=4)
        t2 = fractal_noise(rng, p, p, octaves=3)
        s1 = 0.2 + rng.random(b)
        s2 = 0.2 + rng.random(b)
        cubes[i] = t[None] * s1[:, None, None] + (1 - t[None]) * t2[None] * s2[:, None, None]
    yy, xx = np.mgrid[0:p, 0:p]
    band = (yy % n) * n + (xx % n)
    mos = np.take_along_axis(cubes, band[None, None].repeat(count, 0), axis=1)
    return mos.astype(np.float32), cubes


# --------------------------------------------------------------------------------------
# Tone curves (the paper's grey-scale modulation), applied independently per view.


def _tone(x: np.ndarray, k: int) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    if k == 0:
        return x
    if k == 1:
        return np.sqrt(x)
    if k == 2:
        return 1.0 - np.sqrt(1.0 - x)
    if k == 3:
        return x**2
    if k == 4:
        return x**4
    if k == 5:
        return 1.0 - (1.0 - x) ** 2
    if k == 6:
        return 1.0 - (1.0 - x) ** 4
    if k == 7:
        return np.log2(x + 1.0)
    return 1.0 - np.log2(2.0 - x)


N_TONES = 9


def tone(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return _tone(x, int(rng.integers(N_TONES))).astype(np.float32)


# --------------------------------------------------------------------------------------
# Procedural synthetic stereo


_INTERP = {}


def _interp_matrix(n_out: int, n_in: int) -> np.ndarray:
    """[n_out, n_in] cubic (Catmull-Rom) interpolation weights, pixel centres aligned
    (align_corners=False), edge clamped."""
    key = (n_out, n_in)
    if key not in _INTERP:
        m = np.zeros((n_out, n_in), np.float32)
        x = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
        i = np.floor(x).astype(int)
        t = x - i
        ws = [
            ((-t + 2) * t - 1) * t / 2,
            ((3 * t - 5) * t * t + 2) / 2,
            ((-3 * t + 4) * t + 1) * t / 2,
            (t - 1) * t * t / 2,
        ]
        for k, wk in enumerate(ws):
            j = np.clip(i - 1 + k, 0, n_in - 1)
            np.add.at(m, (np.arange(n_out), j), wk)
        _INTERP[key] = m
    return _INTERP[key]


def _upsample(g: np.ndarray, h: int, w: int) -> np.ndarray:
    """Separable cubic upsampling of a small grid g to [h, w] (numpy, no threads)."""
    return (_interp_matrix(h, g.shape[0]) @ g.astype(np.float32) @ _interp_matrix(w, g.shape[1]).T).astype(np.float32)


def fractal_noise(rng: np.random.Generator, h: int, w: int, octaves: int = 5) -> np.ndarray:
    """Multi-octave value noise in [0, 1]."""
    out = np.zeros((h, w), np.float32)
    amp = 1.0
    pers = rng.uniform(0.35, 0.8)
    cell = rng.uniform(24, 96)
    tot = 0.0
    for _ in range(octaves):
        gh = max(2, int(h / cell) + 2)
        gw = max(2, int(w / cell) + 2)
        out += amp * _upsample(rng.random((gh, gw)), h, w)
        tot += amp
        amp *= pers
        cell = max(1.0, cell / 2.0)
    out /= tot
    lo, hi = out.min(), out.max()
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0, 1)


def texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A layer texture in [0, 1]: noise, stripes, blobs, flat with fine grain, or a mix."""
    kind = rng.integers(5)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == 0:
        t = fractal_noise(rng, h, w, octaves=int(rng.integers(3, 7)))
    elif kind == 1:
        ang = rng.uniform(0, np.pi)
        f = rng.uniform(0.05, 0.6)
        t = 0.5 + 0.5 * np.sin(f * (np.cos(ang) * xx + np.sin(ang) * yy) + rng.uniform(0, 6.3))
        t = 0.6 * t + 0.4 * fractal_noise(rng, h, w, 4)
    elif kind == 2:
        t = np.full((h, w), rng.uniform(0.1, 0.9), np.float32)
        for _ in range(int(rng.integers(5, 40))):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            r = rng.uniform(2, 20)
            t[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = rng.uniform(0, 1)
        t = 0.8 * t + 0.2 * fractal_noise(rng, h, w, 5)
    elif kind == 3:
        # nearly flat (Middlebury-like weakly textured walls) + fine grain + shading
        t = rng.uniform(0.2, 0.8) + 0.15 * (fractal_noise(rng, h, w, 3) - 0.5)
        t = t + 0.04 * rng.standard_normal((h, w)).astype(np.float32)
    else:
        a = fractal_noise(rng, h, w, 6)
        b = fractal_noise(rng, h, w, 2)
        t = np.where(b > 0.5, a, 1 - a * 0.7)
    c = rng.uniform(0.3, 1.0)
    return np.clip(0.5 + c * (t - 0.5) + rng.uniform(-0.2, 0.2), 0, 1).astype(np.float32)


def _shape_mask(rng: np.random.Generator, h: int, w: int, x0: float) -> np.ndarray:
    """A random shape (ellipse, box or polygon), soft edged, in layer coordinates."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cy, cx = rng.uniform(0, h), rng.uniform(0, w - x0) + x0
    ry, rx = rng.uniform(h * 0.08, h * 0.5), rng.uniform(w * 0.05, w * 0.35)
    kind = rng.integers(3)
    if kind == 0:
        d = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 - 1.0
        d = d * min(rx, ry) * 0.5
    elif kind == 1:
        ang = rng.uniform(0, np.pi)
        u = np.cos(ang) * (xx - cx) + np.sin(ang) * (yy - cy)
        v = -np.sin(ang) * (xx - cx) + np.cos(ang) * (yy - cy)
        d = np.maximum(np.abs(u) - rx, np.abs(v) - ry)
    else:
        k = int(rng.integers(3, 8))
        angs = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = rng.uniform(0.4, 1.0, k)
        px = cx + rx * rad * np.cos(angs)
        py = cy + ry * rad * np.sin(angs)
        inside = np.zeros((h, w), bool)
        j = k - 1
        for i in range(k):  # even-odd rule
            cond = ((py[i] > yy) != (py[j] > yy)) & (
                xx < (px[j] - px[i]) * (yy - py[i]) / (py[j] - py[i] + 1e-9) + px[i]
            )
            inside ^= cond
            j = i
        return inside.astype(np.float32)
    return np.clip(0.5 - d, 0, 1).astype(np.float32)


def _sample_x(img: np.ndarray, u: np.ndarray, x0: float) -> np.ndarray:
    """Linear interpolation of img [h, wl] along rows at layer columns u + x0."""
    wl = img.shape[1]
    q = np.clip(u + x0, 0, wl - 1.001)
    i0 = np.floor(q).astype(np.int64)
    a = q - i0
    v0 = np.take_along_axis(img, i0, axis=1)
    v1 = np.take_along_axis(img, i0 + 1, axis=1)
    return v0 * (1 - a) + v1 * a


def synthetic_stereo(seed: int, index: int, h: int, w: int, dmax: float = 96.0) -> dict:
    """One procedural rectified pair: textured layers at piecewise planar disparities with
    occlusions, each view with its own tone curve, gain and noise. Returns left, right
    [h, w] f32 in [0, 1], disp [h, w] (NaN invalid: occluded or out of view), valid."""
    rng = np.random.default_rng([seed, index])
    pad = int(dmax) + 32
    wl = w + 2 * pad
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # Disparity range of this scene: Middlebury-like 0..64 mostly, sometimes larger.
    top = rng.uniform(16, dmax) if rng.random() < 0.4 else rng.uniform(8, 64)
    nlayers = int(rng.integers(2, 7))
    params = []
    base_d = rng.uniform(0, top * 0.5)
    for li in range(nlayers):
        if li == 0:
            a = base_d
        else:
            a = rng.uniform(base_d, top)
        bx = rng.uniform(-0.08, 0.08) if rng.random() < 0.7 else 0.0
        cy = rng.uniform(-0.08, 0.08) if rng.random() < 0.7 else 0.0
        params.append((a, bx, cy))
    # order far -> near by mean disparity (background first)
    order = [0] + sorted(range(1, nlayers), key=lambda i: params[i][0])
    views = {"L": None, "R": None}
    layer_id = {}
    dmap = {}
    for vname in ("L", "R"):
        img = np.zeros((h, w), np.float32)
        lid = np.full((h, w), -1, np.int64)
        dd = np.full((h, w), np.nan, np.float32)
        views[vname] = img
        layer_id[vname] = lid
        dmap[vname] = dd
    for li in order:
        a, bx, cyy = params[li]
        lrng = np.random.default_rng([seed, index, li])
        tex = texture(lrng, h, wl)
        # per-view spectral difference: mix with another texture, sometimes inverted
        tex_r = tex
        alpha = lrng.uniform(0, 0.35)
        if alpha > 0.05:
            tex_r = (1 - alpha) * tex + alpha * texture(lrng, h, wl)
        if lrng.random() < 0.08:
            tex_r = 1.0 - tex_r
        shade_l = 0.7 + 0.6 * fractal_noise(lrng, h, w, 2)
        mask = np.ones((h, wl), np.float32) if li == 0 else _shape_mask(lrng, h, wl, pad)
        # disparity of the layer at layer column u (== left x): d = a + bx (u - w/2) + c (y - h/2)
        for vname in ("L", "R"):
            if vname == "L":
                u = xx
            else:
                # x_r = u - d(u) -> u = (x_r + a + bx (-w/2) + c (y - h/2)) / (1 - bx)
                u = (xx + a - bx * w / 2 + cyy * (yy - h / 2)) / (1 - bx)
            d = a + bx * (u - w / 2) + cyy * (yy - h / 2)
            t = _sample_x(tex if vname == "L" else tex_r, u, pad)
            m = _sample_x(mask, u, pad)
            if vname == "L":
                t = t * shade_l
            else:
                t = t * _sample_x(np.pad(shade_l, ((0, 0), (pad, pad)), mode="edge"), u, pad)
            views[vname] = views[vname] * (1 - m) + t * m
            on = m > 0.5
            layer_id[vname][on] = li
            dmap[vname][on] = d[on]
    dl = dmap["L"]
    # valid: the left pixel's surface point is the visible one in the right view
    xr = xx - dl
    ok = np.isfinite(dl) & (xr >= 0) & (xr <= w - 1)
    xr_c = np.clip(np.nan_to_num(xr), 0, w - 1)
    i0 = np.floor(xr_c).astype(np.int64)
    i1 = np.minimum(i0 + 1, w - 1)
    lr = layer_id["R"]
    same = (np.take_along_axis(lr, i0, 1) == layer_id["L"]) & (np.take_along_axis(lr, i1, 1) == layer_id["L"])
    valid = ok & same
    out = {}
    for vname, key in (("L", "left"), ("R", "right")):
        v = views[vname]
        g = rng.uniform(0.6, 1.2)
        v = np.clip(v * g + rng.uniform(-0.1, 0.1), 0, 1)
        v = tone(v, rng)
        v = v + rng.uniform(0, 0.02) * rng.standard_normal(v.shape).astype(np.float32)
        out[key] = np.clip(v, 0, 1).astype(np.float32)
    disp = np.where(valid, dl, np.nan).astype(np.float32)
    out["disp"] = disp
    out["valid"] = valid
    return out


# --------------------------------------------------------------------------------------
# Stereo datasets, crops, augmentation and initialisations


class StereoData:
    """hil-sim stereo folders (train/val split per folder) + the synthetic generator."""

    def __init__(self, dirs: list[str]):
        self.sets = []
        for d in dirs:
            s = {
                "left": np.load(os.path.join(d, "left.npy"), mmap_mode="r"),
                "right": np.load(os.path.join(d, "right.npy"), mmap_mode="r"),
                "disp": np.load(os.path.join(d, "disp.npy"), mmap_mode="r"),
                "name": os.path.basename(os.path.normpath(d)),
                "meta": load_meta(d),
            }
            vp = os.path.join(d, "valid.npy")
            s["valid"] = np.load(vp, mmap_mode="r") if os.path.exists(vp) else None
            tr, va = split(s["left"].shape[0])
            s["train"] = list(tr)
            s["val"] = list(va)
            self.sets.append(s)

    def get(self, k: int, i: int) -> dict:
        s = self.sets[k]
        d = np.asarray(s["disp"][i, 0], np.float32)
        v = np.isfinite(d)
        if s["valid"] is not None:
            v &= np.asarray(s["valid"][i, 0]) > 0
        xr = np.arange(d.shape[1])[None, :] - np.nan_to_num(d)
        v &= (xr >= 0) & (xr <= d.shape[1] - 1)  # the match lies inside the right crop
        return {
            "left": np.asarray(s["left"][i, 0], np.float32),
            "right": np.asarray(s["right"][i, 0], np.float32),
            "disp": np.where(v, d, np.nan).astype(np.float32),
            "valid": v,
        }


def crop(sample: dict, h: int, w: int, rng: np.random.Generator) -> dict:
    """Random crop of both views (same window), pad by edge if smaller; pixels whose match
    leaves the crop become invalid."""
    H, W = sample["left"].shape
    out = {}
    if H < h or W < w:
        ph, pw = max(0, h - H), max(0, w - W)
        for k in ("left", "right"):
            out[k] = np.pad(sample[k], ((0, ph), (0, pw)), mode="edge")
        out["disp"] = np.pad(sample["disp"], ((0, ph), (0, pw)), constant_values=np.nan)
        sample = out
        H, W = sample["left"].shape
    y0 = int(rng.integers(0, H - h + 1))
    x0 = int(rng.integers(0, W - w + 1))
    out = {k: sample[k][y0 : y0 + h, x0 : x0 + w] for k in ("left", "right", "disp")}
    d = out["disp"]
    xr = np.arange(w)[None, :] - d
    v = np.isfinite(d) & (xr >= 0) & (xr <= w - 1)
    out["disp"] = np.where(v, d, np.nan).astype(np.float32)
    out["valid"] = v
    return out


def augment(s: dict, rng: np.random.Generator, tones: bool = True) -> dict:
    """Per-view tone curves, gain and noise; vertical flip of both views together."""
    out = dict(s)
    if tones:
        for k in ("left", "right"):
            v = s[k]
            lo, hi = np.percentile(v, [0.5, 99.5])
            v = np.clip((v - lo) / max(hi - lo, 1e-4), 0, 1)  # stretch to 0..1 first
            out[k] = tone(v, rng)
            if rng.random() < 0.5:
                out[k] = out[k] + rng.uniform(0, 0.015) * rng.standard_normal(v.shape).astype(np.float32)
    if rng.random() < 0.5:
        for k in ("left", "right", "disp", "valid"):
            out[k] = out[k][::-1]
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def block_mean(disp: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Down-sampled disparity (mean of valid pixels per r x r block) and its validity
    (all pixels of the block valid)."""
    h, w = disp.shape
    d = disp[: h // r * r, : w // r * r].reshape(h // r, r, w // r, r)
    v = np.isfinite(d)
    cnt = v.sum(axis=(1, 3))
    m = np.where(v, d, 0).sum(axis=(1, 3)) / np.maximum(cnt, 1)
    return np.where(cnt > 0, m, np.nan).astype(np.float32), cnt == r * r


def smooth_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    g = rng.standard_normal((int(rng.integers(2, 6)), int(rng.integers(2, 8))))
    return _upsample(g, h, w)


def make_init(disp: np.ndarray, r: int, rng: np.random.Generator, mode: str | None = None) -> np.ndarray:
    """An initial disparity at 1/r resolution in input pixels: the ground truth (downsampled)
    perturbed: 'warm' (small noise: the previous frame), 'offset' (a constant offset up to
    +-48 px plus smooth noise), or 'const' (the mean disparity: a cold start)."""
    low, _ = block_mean(disp, r)
    h, w = low.shape
    fin = np.isfinite(low)
    mean = float(np.nanmean(low)) if fin.any() else 0.0
    low = np.where(fin, low, mean)
    if mode is None:
        u = rng.random()
        mode = "warm" if u < 0.3 else ("offset" if u < 0.75 else "const")
    if mode == "warm":
        init = low + rng.uniform(-3, 3) + rng.uniform(0, 2) * smooth_noise(rng, h, w)
        init = init + rng.uniform(0, 0.5) * rng.standard_normal((h, w))
    elif mode == "offset":
        init = low + rng.uniform(-48, 48) + rng.uniform(0, 8) * smooth_noise(rng, h, w)
    else:
        init = np.full((h, w), mean + rng.uniform(-8, 8))
    return init.astype(np.float32)


class StereoBatcher:
    """Deterministic training batches: a mix of hil-sim pairs and synthetic pairs."""

    def __init__(self, data: StereoData | None, h: int, w: int, r: int, seed: int, synth_frac: float):
        self.data = data
        self.h, self.w, self.r = h, w, r
        self.seed = seed
        self.synth_frac = synth_frac if data is not None and data.sets else 1.0
        self.rng = np.random.default_rng(seed)
        self.pool = []
        if data is not None:
            for k, s in enumerate(data.sets):
                self.pool += [(k, i) for i in s["train"]]
        self.order = []
        self.n_synth = 0

    def _next_real(self):
        if not self.order:
            self.order = [self.pool[j] for j in self.rng.permutation(len(self.pool))]
        return self.order.pop()

    def sample(self) -> dict:
        if self.rng.random() < self.synth_frac:
            s = synthetic_stereo(self.seed + 1000, self.n_synth, self.h, self.w)
            self.n_synth += 1
            s = augment(s, self.rng, tones=False)  # synthetic pairs are tone-curved already
        else:
            k, i = self._next_real()
            s = crop(self.data.get(k, i), self.h, self.w, self.rng)
            s = augment(s, self.rng, tones=True)
        s["init"] = make_init(s["disp"], self.r, self.rng)
        return s

    def batch(self, b: int) -> dict:
        ss = [self.sample() for _ in range(b)]
        return collate(ss)


def collate(ss: list[dict]) -> dict:
    out = {}
    for k in ("left", "right", "disp", "init"):
        out[k] = torch.from_numpy(np.stack([s[k] for s in ss])[:, None].astype(np.float32))
    out["valid"] = torch.from_numpy(np.stack([s["valid"] for s in ss])[:, None])
    return out
