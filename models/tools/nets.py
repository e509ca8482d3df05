"""Model definitions of specfuse's networks (PyTorch; developer-only, CI never imports it).

Four models, every one exportable to ONNX (opset 17, TorchScript exporter) with dynamic
batch, height and width:

- ``demosaic_vis16`` / ``demosaic_nir25``: :class:`DemosaicLight` (Wisotzky et al.
  demosaicking: mosaic-to-cube branch + ResNet branch at H/n x W/n, feature add, two
  transposed convolutions), predicting a residual over a fixed in-graph weighted-bilinear
  interpolation. ``demosaic_nir25_guided`` (experimental, not committed):
  :class:`GuidedDemosaic`, which also inputs the edge's pseudo-panchromatic image.
- ``stereonet``: :class:`StereoNet`, a compact rectified stereo network with a warm start
  (cost volume of residual offsets around ``disp_init``).
- ``raft_gray``: :class:`RaftSmallGray`, RAFT-small (Teed & Deng 2020) adapted to grey input,
  2 unrolled iterations from ``flow_init``.

Shapes and units are the I/O contracts of models/README.md; nothing here reads files.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

# --------------------------------------------------------------------------------------
# Shared helpers (all built from ops the TorchScript ONNX exporter maps at opset 17, with
# every coordinate grid derived from the input's shape in-graph: CumSum over ones).


def _coords_x(t: torch.Tensor) -> torch.Tensor:
    """Column index 0..W-1 (float) broadcast to t's shape [B, 1, H, W]."""
    return torch.cumsum(torch.ones_like(t), dim=3) - 1.0


def _coords_y(t: torch.Tensor) -> torch.Tensor:
    """Row index 0..H-1 (float) broadcast to t's shape [B, 1, H, W]."""
    return torch.cumsum(torch.ones_like(t), dim=2) - 1.0


def _per_image_norm(x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Zero mean, unit standard deviation per image and channel (cross-spectral inputs
    have unrelated brightness mappings)."""
    m = x.mean(dim=(2, 3), keepdim=True)
    v = ((x - m) ** 2).mean(dim=(2, 3), keepdim=True)
    return (x - m) / torch.sqrt(v + eps * eps)


def softmax_ch(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Softmax as Exp/ReduceSum (onnxruntime's Softmax over a non-last axis transposes,
    which is slow at full size)."""
    e = torch.exp(x - x.max(dim=dim, keepdim=True)[0])
    return e / e.sum(dim=dim, keepdim=True)


def _shift_stack3(x: torch.Tensor) -> torch.Tensor:
    """The 3x3 neighbourhood of a one-channel map [B,1,H,W] as [B,9,H,W] (replicate
    padding), row-major offsets (-1,-1), (-1,0), ... (1,1)."""
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    h = x.shape[2]
    w = x.shape[3]
    outs = []
    for dy in range(3):
        for dx in range(3):
            outs.append(p[:, :, dy : dy + h, dx : dx + w])
    return torch.cat(outs, dim=1)


def convex_upsample(x: torch.Tensor, mask: torch.Tensor, r: int) -> torch.Tensor:
    """Convex upsampling (RAFT): each fine pixel is a softmax-weighted combination of the
    3x3 coarse neighbours. x [B,1,h,w], mask [B,9*r*r,h,w] -> [B,1,h*r,w*r]. Values
    are not rescaled (callers convert units)."""
    b = mask.shape[0]
    h = mask.shape[2]
    w = mask.shape[3]
    m = softmax_ch(mask.reshape(b, 9, r * r, h, w), dim=1)
    nb = _shift_stack3(x).unsqueeze(2)  # [B,9,1,h,w]
    up = (m * nb).sum(dim=1)  # [B,r*r,h,w]
    return F.pixel_shuffle(up, r)


class ResBlock(nn.Module):
    def __init__(self, c: int, dilation: int = 1):
        super().__init__()
        self.c1 = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation)
        self.c2 = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation)

    def forward(self, x):
        return F.relu(x + self.c2(F.relu(self.c1(x))))


# --------------------------------------------------------------------------------------
# Demosaicing


def tri_kernel(n: int) -> torch.Tensor:
    """1-D triangle tri(d/n), d = -(n-1)..(n-1) (support 2n-1)."""
    d = torch.arange(-(n - 1), n, dtype=torch.float32)
    return 1.0 - d.abs() / n


class WeightedBilinear(nn.Module):
    """Fixed weighted bilinear interpolation (Brauers & Aach), the same as the Rust ``wb``
    method on a complete mosaic: each band's samples filtered with the separable tri(d/n)
    kernel (support 2n-1) and normalised by the same filter of the sample mask, so image
    borders are right. No trainable parameters.

    Computed polyphase at H/n x W/n: the full-resolution pixel at offset o = (i, j) of a
    pattern cell sees only the band's samples in the 3x3 neighbouring cells, so
    numerator and denominator are a fixed grouped 3x3 Conv (band c -> n*n offsets) on
    pixel_unshuffle(mosaic, n) resp. on ones (zero padding = no samples outside), then
    pixel_shuffle(n). Identical to placing the samples sparsely (one-hot transposed
    convolution) and filtering at full resolution, without the full-resolution work."""

    def __init__(self, n: int):
        super().__init__()
        self.n = n
        b = n * n
        t = tri_kernel(n)  # index d + n - 1
        w = torch.zeros(b * b, 1, 3, 3)
        for c in range(b):
            rc, cc = divmod(c, n)
            for o in range(b):
                i, j = divmod(o, n)
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        # sample of band c in cell (y+dy, x+dx) at full-res distance
                        ey = dy * n + rc - i
                        ex = dx * n + cc - j
                        if abs(ey) < n and abs(ex) < n:
                            w[c * b + o, 0, dy + 1, dx + 1] = t[ey + n - 1] * t[ex + n - 1]
        self.register_buffer("kernel", w)

    def forward(self, mosaic: torch.Tensor) -> torch.Tensor:
        b = self.n * self.n
        u = F.pixel_unshuffle(mosaic, self.n)
        num = F.conv2d(u, self.kernel, padding=1, groups=b)
        den = F.conv2d(torch.ones_like(u), self.kernel, padding=1, groups=b)
        return F.pixel_shuffle(num / den, self.n)


def ppi_kernel(n: int) -> torch.Tensor:
    """1-D factor of Mihoubi's PPI kernel M (one sample of every band in its support): the
    box 1/n (length n) for odd n, [1/2, 1, .., 1, 1/2] / n (length n+1) for even n; the Rust
    ``ppi_kernel``."""
    if n % 2 == 1:
        return torch.full((n,), 1.0 / n)
    k = torch.full((n + 1,), 1.0 / n)
    k[0] *= 0.5
    k[-1] *= 0.5
    return k


def linear_ppi(mosaic: torch.Tensor, n: int) -> torch.Tensor:
    """The pseudo-panchromatic image without the edge-sensitive refinement: the mosaic
    filtered with M (separable, normalised by the in-bounds weight at borders), as the Rust
    ``ppi`` without ``refine``. A stand-in guide where the edge's refined PPI is not at
    hand (synthetic development data, golden tensors)."""
    k = ppi_kernel(n).to(mosaic.dtype)
    p = (k.numel() - 1) // 2
    kx, ky = k.reshape(1, 1, 1, -1), k.reshape(1, 1, -1, 1)
    num = F.conv2d(F.conv2d(mosaic, kx, padding=(0, p)), ky, padding=(p, 0))
    den_x = F.conv2d(torch.ones_like(mosaic[:1, :, :1, :]), kx, padding=(0, p))
    den_y = F.conv2d(torch.ones_like(mosaic[:1, :, :, :1]), ky, padding=(p, 0))
    return num / (den_x * den_y)


def wb_reference(mosaic: torch.Tensor, n: int) -> torch.Tensor:
    """Weighted bilinear the direct way (sparse samples, full-resolution normalised
    convolution); the test of :class:`WeightedBilinear`."""
    b = n * n
    place = torch.zeros(b, 1, n, n)
    for k in range(b):
        place[k, 0, k // n, k % n] = 1.0
    t = tri_kernel(n)
    k2 = (t[:, None] * t[None, :]).expand(b, 1, 2 * n - 1, 2 * n - 1).contiguous()

    def sparse(x):
        return F.conv_transpose2d(F.pixel_unshuffle(x, n), place, stride=n, groups=b)

    num = F.conv2d(sparse(mosaic), k2, padding=n - 1, groups=b)
    den = F.conv2d(sparse(torch.ones_like(mosaic)), k2, padding=n - 1, groups=b)
    return num / den


def deconv_as_conv_shuffle(x: torch.Tensor, m: nn.ConvTranspose2d, r: int) -> torch.Tensor:
    """ConvTranspose2d(k=r, stride=r) computed as its equivalent 1x1 Conv + pixel_shuffle
    (onnxruntime's ConvTranspose is several times slower)."""
    cin, cout = m.weight.shape[0], m.weight.shape[1]
    w = m.weight.permute(1, 2, 3, 0).reshape(cout * r * r, cin, 1, 1)
    bias = m.bias.repeat_interleave(r * r)
    return F.pixel_shuffle(F.conv2d(x, w, bias), r)


def deconv3_as_conv(x: torch.Tensor, m: nn.ConvTranspose2d) -> torch.Tensor:
    """ConvTranspose2d(k=3, stride=1, padding=1) as the equivalent Conv2d (flipped kernel)."""
    w = m.weight.transpose(0, 1).flip(2, 3)
    return F.conv2d(x, w, m.bias, padding=1)


class Demosaic(nn.Module):
    """Wisotzky demosaicking network for an n x n MSFA.

    mosaic [B,1,H,W] (H, W multiples of n; band row*n+col at (y%n, x%n) == (row, col)) ->
    cube [B,n*n,H,W] in pattern order. Two parallel feature branches at H/n x W/n:
    mosaic-to-cube (Conv2d(1,C,k=n,s=n)) and ResNet (pixel_unshuffle(n) -> conv -> residual
    blocks); feature add; ConvTranspose2d(C,U,k=n,s=n) and ConvTranspose2d(U,n*n,3,p=1) up
    to full resolution (computed as their equivalent convolutions). The network output is
    a residual over the fixed weighted bilinear interpolation (:class:`WeightedBilinear`)."""

    def __init__(self, n: int, c: int = 64, blocks: int = 3, up: int = 32):
        super().__init__()
        self.n = n
        self.base = WeightedBilinear(n)
        self.m2c = nn.Conv2d(1, c, n, stride=n)
        self.head = nn.Conv2d(n * n, c, 3, padding=1)
        self.res = nn.Sequential(*[ResBlock(c) for _ in range(blocks)])
        self.up1 = nn.ConvTranspose2d(c, up, n, stride=n)
        self.up2 = nn.ConvTranspose2d(up, n * n, 3, stride=1, padding=1)
        nn.init.zeros_(self.up2.weight)
        nn.init.zeros_(self.up2.bias)

    def forward(self, mosaic: torch.Tensor) -> torch.Tensor:
        base = self.base(mosaic)
        f = self.m2c(mosaic) + self.res(F.relu(self.head(F.pixel_unshuffle(mosaic, self.n))))
        u = F.relu(deconv_as_conv_shuffle(F.relu(f), self.up1, self.n))
        return base + deconv3_as_conv(u, self.up2)


class DemosaicLight(Demosaic):
    """:class:`Demosaic` sized for full sensor frames on a small CPU (a VIS+NIR pair in
    well under a second): C channels at H/n x W/n, the first transposed convolution goes
    straight to the n*n bands (ConvTranspose2d(C, n*n, k=n, s=n)) and the second is per
    band (depthwise ConvTranspose2d(n*n, n*n, 3, p=1, groups=n*n)), so no dense
    convolution runs at full resolution. Still a residual over the fixed weighted
    bilinear interpolation."""

    def __init__(self, n: int, c: int = 32, blocks: int = 4):
        super().__init__(n, c=c, blocks=blocks, up=n * n)
        b = n * n
        self.up2 = nn.ConvTranspose2d(b, b, 3, stride=1, padding=1, groups=b)
        nn.init.zeros_(self.up2.weight)
        nn.init.zeros_(self.up2.bias)

    def forward(self, mosaic: torch.Tensor) -> torch.Tensor:
        base = self.base(mosaic)
        f = self.m2c(mosaic) + self.res(F.relu(self.head(F.pixel_unshuffle(mosaic, self.n))))
        u = deconv_as_conv_shuffle(F.relu(f), self.up1, self.n)
        # A depthwise transposed 3x3 convolution is the convolution with the flipped kernel.
        w = self.up2.weight.flip(2, 3)
        return base + F.conv2d(u, w, self.up2.bias, padding=1, groups=self.n * self.n)


class GuidedDemosaic(DemosaicLight):
    """:class:`DemosaicLight` guided by the pseudo-panchromatic image (PPI) that the edge
    computes beside it (Mihoubi et al. 2017's edge-sensitive estimate, Rust
    ``Demosaicer::ppi`` with refinement): a second input ``ppi`` [B,1,H,W].

    PPID is linear in its inputs: ``ppi + WB(mosaic - ppi) = WB(mosaic) + h`` with
    ``h = ppi - WB(ppi)``, the PPI's detail that each band's sampling misses. The fixed
    base blends the two classic methods, ``WB(mosaic) + alpha * h``: ``alpha`` in (0, 1),
    per band and pattern cell, is predicted from the features (a 1x1 Conv and a sigmoid at
    H/n x W/n, repeated over the cell), so the network can take PPID where the PPI is
    reliable and weighted bilinear where the raw samples' noise, which PPID passes on in
    full, dominates. A learned residual goes on top, as in :class:`DemosaicLight`. The
    ResNet branch sees the PPI's polyphase components beside the mosaic's.

    With ``steer=False`` there is no ``alpha``: the base is PPID itself, and with the last
    layer zero (untrained) the network is exactly the Rust ``ppid``."""

    def __init__(self, n: int, c: int = 32, blocks: int = 4, steer: bool = True, alpha_bias: float = 3.0):
        super().__init__(n, c=c, blocks=blocks)
        self.head = nn.Conv2d(2 * n * n, c, 3, padding=1)
        self.alpha = nn.Conv2d(c, n * n, 1) if steer else None
        if self.alpha is not None:
            nn.init.zeros_(self.alpha.weight)
            nn.init.constant_(self.alpha.bias, alpha_bias)

    def forward(self, mosaic: torch.Tensor, ppi: torch.Tensor) -> torch.Tensor:
        n = self.n
        wb = self.base(mosaic)
        h = ppi - self.base(ppi)
        x = torch.cat([F.pixel_unshuffle(mosaic, n), F.pixel_unshuffle(ppi, n)], dim=1)
        f = F.relu(self.m2c(mosaic) + self.res(F.relu(self.head(x))))
        if self.alpha is not None:
            h = h * F.interpolate(torch.sigmoid(self.alpha(f)), scale_factor=float(n), mode="nearest")
        u = deconv_as_conv_shuffle(f, self.up1, n)
        w = self.up2.weight.flip(2, 3)
        return wb + h + F.conv2d(u, w, self.up2.bias, padding=1, groups=n * n)


class GuidedDetailDemosaic(DemosaicLight):
    """:class:`DemosaicLight` plus the PPI's detail, gated: inputs ``mosaic`` and ``ppi``
    [B,1,H,W], the mosaic's pseudo-panchromatic image (Mihoubi et al. 2017's edge-sensitive
    estimate, the Rust ``Demosaicer::ppi`` with refinement, which the edge computes beside
    the network).

    ``h = ppi - WB(ppi)`` is what separates PPID from weighted bilinear (``ppi + WB(mosaic -
    ppi) = WB(mosaic) + h``): the PPI's pixel-scale detail that each band's sparse sampling
    misses. The output is ``WB(mosaic) + g * alpha * h + residual``: ``alpha`` in (0, 1) per
    band and pattern cell from the shared features (a 1x1 Conv and a sigmoid at H/n x W/n,
    repeated over the cell), ``g`` a learned per-band gain, so the network takes the PPI's
    detail where the mosaic is clean and textured and leaves it where the raw samples'
    noise, which the PPI passes to every band, dominates. The ResNet branch sees the PPI's
    polyphase components beside the mosaic's. ``g``, ``alpha`` and the PPI's input
    channels of the head start at zero, so the untrained extension is exactly
    :class:`DemosaicLight` and a trained ``DemosaicLight`` seeds it unchanged
    (``--init-ckpt``: :attr:`fresh`, :meth:`adapt_init`)."""

    fresh = ("alpha.weight", "alpha.bias", "gain")

    def __init__(self, n: int, c: int = 32, blocks: int = 4):
        super().__init__(n, c=c, blocks=blocks)
        b = n * n
        self.head = nn.Conv2d(2 * b, c, 3, padding=1)
        self.alpha = nn.Conv2d(c, b, 1)
        nn.init.zeros_(self.alpha.weight)
        nn.init.zeros_(self.alpha.bias)
        self.gain = nn.Parameter(torch.zeros(1, b, 1, 1))

    def adapt_init(self, src: dict) -> None:
        """A :class:`DemosaicLight` head (mosaic channels only) gets zero PPI channels."""
        w = src.get("head.weight")
        if w is not None and w.shape[1] == self.n * self.n:
            src["head.weight"] = torch.cat([w, torch.zeros_like(w)], dim=1)

    def forward(self, mosaic: torch.Tensor, ppi: torch.Tensor) -> torch.Tensor:
        # Everything but the residual's last (per-band 3x3) layer is computed polyphase, as
        # [B, bands, n*n offsets, H/n, W/n] (the layout pixel_shuffle reads), so that the
        # gate broadcasts over a cell's offsets and the PPI over the bands without
        # full-resolution copies; one pixel_shuffle at the end.
        residual, gate = self.forward_parts(mosaic, ppi)
        n, b = self.n, self.n * self.n
        um, up = F.pixel_unshuffle(mosaic, n), F.pixel_unshuffle(ppi, n)
        hh, ww = um.shape[-2], um.shape[-1]
        den = F.conv2d(torch.ones_like(um), self.base.kernel, padding=1, groups=b)
        wb = F.conv2d(um, self.base.kernel, padding=1, groups=b) / den
        wb_ppi = F.conv2d(up, self.base.kernel, padding=1, groups=b) / den
        detail = up.reshape(-1, 1, b, hh, ww) - wb_ppi.reshape(-1, b, b, hh, ww)
        base = (wb.reshape(-1, b, b, hh, ww) + gate.reshape(-1, b, 1, hh, ww) * detail).reshape(-1, b * b, hh, ww)
        return F.pixel_shuffle(base, n) + residual

    def forward_parts(self, mosaic: torch.Tensor, ppi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The learned parts of :meth:`forward` and the exported graph (outputs
        ``residual`` [B, bands, H, W] and ``detail_gate`` [B, bands, H/n, W/n], ``g *
        alpha``): the fixed rest, ``WB(mosaic) + gate * (ppi - WB(ppi))``, is the classic
        weighted bilinear and PPI detail, which the edge computes in one pass over the
        frame (:func:`cube_from_parts`; Rust ``Demosaicer::gated_detail``) instead of a
        dozen full-size tensors in ONNX Runtime."""
        n, b = self.n, self.n * self.n
        um, up = F.pixel_unshuffle(mosaic, n), F.pixel_unshuffle(ppi, n)
        f = F.relu(self.m2c(mosaic) + self.res(F.relu(self.head(torch.cat([um, up], dim=1)))))
        gate = self.gain * torch.sigmoid(self.alpha(f))
        u = deconv_as_conv_shuffle(f, self.up1, n)
        w = self.up2.weight.flip(2, 3)
        return F.conv2d(u, w, self.up2.bias, padding=1, groups=b), gate

    def forward_reference(self, mosaic: torch.Tensor, ppi: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` written at full resolution; export.py checks that they agree."""
        n = self.n
        wb = self.base(mosaic)
        h = ppi - self.base(ppi)
        x = torch.cat([F.pixel_unshuffle(mosaic, n), F.pixel_unshuffle(ppi, n)], dim=1)
        f = F.relu(self.m2c(mosaic) + self.res(F.relu(self.head(x))))
        a = F.interpolate(torch.sigmoid(self.alpha(f)), scale_factor=float(n), mode="nearest")
        u = deconv_as_conv_shuffle(f, self.up1, n)
        w = self.up2.weight.flip(2, 3)
        return wb + self.gain * a * h + F.conv2d(u, w, self.up2.bias, padding=1, groups=n * n)


def cube_from_parts(mosaic: torch.Tensor, ppi: torch.Tensor, residual: torch.Tensor, gate: torch.Tensor, n: int) -> torch.Tensor:
    """The cube of a model exported with the parts contract (``residual``, ``detail_gate``;
    :meth:`GuidedDetailDemosaic.forward_parts`): ``WB(mosaic) + gate * (ppi - WB(ppi)) +
    residual``, the gate repeated over each n x n pattern cell."""
    wb = WeightedBilinear(n).to(mosaic.dtype)
    g = F.interpolate(gate, scale_factor=float(n), mode="nearest")
    return wb(mosaic) + g * (ppi - wb(ppi)) + residual


def parts_view(model: nn.Module) -> nn.Module:
    """``model`` with :meth:`GuidedDetailDemosaic.forward_parts` as its forward, sharing its
    parameters and their names: the graph exported for the parts contract."""
    view = copy.copy(model)
    view.forward = model.forward_parts
    return view


# --------------------------------------------------------------------------------------
# Rectified stereo with warm start


class StereoEncoder(nn.Module):
    """Shared feature encoder to 1/4 resolution."""

    def __init__(self, c: int = 32):
        super().__init__()
        self.c1 = nn.Conv2d(1, 16, 5, stride=2, padding=2)
        self.c2 = nn.Conv2d(16, c, 3, stride=2, padding=1)
        self.r1 = ResBlock(c)
        self.r2 = ResBlock(c, dilation=2)
        self.out = nn.Conv2d(c, c, 1)

    def forward(self, x):
        x = F.relu(self.c1(x))
        x = F.relu(self.c2(x))
        x = self.r2(self.r1(x))
        return self.out(x)


def gather_cols(feat_flat: torch.Tensor, cols: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel vectors of a feature map at integer columns of the same row.

    feat_flat [B*h*w, C] (pixels row-major), cols [B,K,h,w] (float, integer valued), w the
    width as a tensor [1,1,1,1] (float) -> (g [B,h,w,K,C], inside [B,K,h,w]); columns
    outside 0..w-1 read column 0 and are marked outside (the caller zeroes them). One
    Gather of contiguous channel vectors."""
    inside = ((cols >= 0) & (cols <= w - 1)).to(cols.dtype)
    c = torch.minimum(torch.clamp(cols, min=0.0) * inside, w - 1)
    row0 = _coords_y(cols[:, :1]) * w  # [B,1,h,w] first pixel of each row
    bidx = torch.cumsum(torch.ones_like(cols[:, :1, :1, :1]), dim=0) - 1.0  # [B,1,1,1]
    hn = torch.ones_like(cols[:1, :1, :, :1]).sum()  # height
    flat = (bidx * hn * w + row0 + c).to(torch.int64).permute(0, 2, 3, 1)  # [B,h,w,K]
    g = torch.index_select(feat_flat, 0, flat.reshape(-1))
    shp = flat.shape
    return g.reshape(shp[0], shp[1], shp[2], shp[3], feat_flat.shape[1]), inside


def flat_pixels(f: torch.Tensor) -> torch.Tensor:
    """[B,C,h,w] -> [B*h*w, C]."""
    return f.permute(0, 2, 3, 1).reshape(-1, f.shape[1])


def warp_rows(fr: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """fr [B,C,h,w] linearly interpolated along rows at fractional columns xs [B,1,h,w]
    (zeros outside) -> [B,C,h,w]."""
    w = torch.ones_like(xs[:1, :1, :1, :]).sum(dim=3, keepdim=True)
    i0 = torch.floor(xs)
    a = xs - i0
    g, ins = gather_cols(flat_pixels(fr), torch.cat([i0, i0 + 1.0], dim=1), w)  # [B,h,w,2,C]
    g = g * ins.permute(0, 2, 3, 1).unsqueeze(-1)
    a = a.permute(0, 2, 3, 1)  # [B,h,w,1]
    v = g[:, :, :, 0] * (1.0 - a) + g[:, :, :, 1] * a  # [B,h,w,C]
    return v.permute(0, 3, 1, 2)


class StereoNet(nn.Module):
    """Compact rectified stereo network with a warm start.

    left, right [B,1,H,W] grey (each normalised in-graph), disp_init [B,1,H/4,W/4] in input
    pixels; H, W multiples of 8. Outputs disparity [B,1,H,W] and disparity_low
    [B,1,H/4,W/4] in input pixels; left is the reference, x_right = x_left - disparity.

    Cost volume: correlation of left features with right features sampled at
    x - init/4 - k, k in [-R, R] (1/4-grid units, R = 16: +-64 input pixels) -> cost
    filtering -> soft-argmin residual -> refinement on [left features, right features
    warped at the new disparity, residual] -> convex x4 upsampling."""

    def __init__(self, c: int = 32, radius: int = 16):
        super().__init__()
        self.c = c
        self.radius = radius
        k = 2 * radius + 1
        self.enc = StereoEncoder(c)
        self.agg = nn.Sequential(
            nn.Conv2d(k + c, 48, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(48, 48, 3, padding=2, dilation=2),
            nn.ReLU(),
            nn.Conv2d(48, k, 3, padding=1),
        )
        self.refine = nn.Sequential(
            nn.Conv2d(2 * c + 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, padding=2, dilation=2),
            nn.ReLU(),
            nn.Conv2d(32, 1, 3, padding=1),
        )
        self.mask = nn.Sequential(
            nn.Conv2d(c + 1, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 9 * 16, 1),
        )
        self.register_buffer("offsets", torch.arange(-radius, radius + 1, dtype=torch.float32).reshape(1, k, 1, 1))
        self.register_buffer(
            "offsets_ext", torch.arange(-radius - 1, radius + 1, dtype=torch.float32).reshape(1, k + 1, 1, 1)
        )

    def forward_train(self, left: torch.Tensor, right: torch.Tensor, disp_init: torch.Tensor):
        """disparity, disparity_low and the pre-refinement low-res disparity (input pixels)."""
        b = left.shape[0]
        f = self.enc(torch.cat([_per_image_norm(left), _per_image_norm(right)], dim=0))
        fl = f[:b]
        fr = f[b:]
        d0 = disp_init * 0.25  # 1/4-grid units
        jx = _coords_x(d0)
        # Right features at x - d0 - k, k in [-R, R]: with i0 = floor(x - d0), a its fraction,
        # column i0 - k + a lies between the integer columns i0 - k and i0 - k + 1, so the
        # correlation is the linear interpolation of integer-column correlations (one Gather
        # of channel vectors over offsets m = k in [-R-1, R]).
        base = jx - d0
        i0 = torch.floor(base)
        a = base - i0
        w = torch.ones_like(d0[:1, :1, :1, :]).sum(dim=3, keepdim=True)
        g, ins = gather_cols(flat_pixels(fr), i0 - self.offsets_ext, w)  # [B,K+1,h,w,C]
        ci = torch.matmul(g, fl.permute(0, 2, 3, 1).unsqueeze(-1))  # [B,h,w,K+1,1]
        ci = ci.squeeze(-1).permute(0, 3, 1, 2) * ins * (1.0 / self.c)  # [B,K+1,h,w]
        # offsets_ext = [-R-1 .. R]: cost_k = (1 - a) ci[m = k] + a ci[m = k - 1]
        cost = ci[:, 1:] * (1.0 - a) + ci[:, :-1] * a  # [B,K,h,w]
        p = softmax_ch(self.agg(torch.cat([cost, fl], dim=1)), dim=1)
        res = (p * self.offsets).sum(dim=1, keepdim=True)
        d1 = d0 + res
        frw = warp_rows(fr, jx - d1)
        conf = (p * p).sum(dim=1, keepdim=True)  # peakedness in (0, 1]
        d2 = d1 + self.refine(torch.cat([fl, frw, res * (1.0 / self.radius), conf], dim=1))
        m = self.mask(torch.cat([fl, d2 * 0.1], dim=1))
        up = convex_upsample(d2, m, 4)
        return up * 4.0, d2 * 4.0, d1 * 4.0

    def forward(self, left: torch.Tensor, right: torch.Tensor, disp_init: torch.Tensor):
        up, low, _ = self.forward_train(left, right, disp_init)
        return up, low


# --------------------------------------------------------------------------------------
# RAFT-small, grey input


class Bottleneck(nn.Module):
    """RAFT's BottleneckBlock (planes/4 bottleneck) with optional instance norm."""

    def __init__(self, cin: int, planes: int, norm: bool, stride: int = 1):
        super().__init__()
        mid = planes // 4
        self.conv1 = nn.Conv2d(cin, mid, 1)
        self.conv2 = nn.Conv2d(mid, mid, 3, padding=1, stride=stride)
        self.conv3 = nn.Conv2d(mid, planes, 1)
        mk = (lambda c: nn.InstanceNorm2d(c)) if norm else (lambda c: nn.Identity())
        self.n1, self.n2, self.n3 = mk(mid), mk(mid), mk(planes)
        self.down = None
        if stride != 1 or cin != planes:
            self.down = nn.Sequential(nn.Conv2d(cin, planes, 1, stride=stride), mk(planes))

    def forward(self, x):
        y = F.relu(self.n1(self.conv1(x)))
        y = F.relu(self.n2(self.conv2(y)))
        y = F.relu(self.n3(self.conv3(y)))
        if self.down is not None:
            x = self.down(x)
        return F.relu(x + y)


class SmallEncoder(nn.Module):
    """RAFT's SmallEncoder (1/8 resolution), one input channel."""

    def __init__(self, out_dim: int, norm: bool):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 32, 7, stride=2, padding=3)
        self.norm1 = nn.InstanceNorm2d(32) if norm else nn.Identity()
        self.layer1 = nn.Sequential(Bottleneck(32, 32, norm), Bottleneck(32, 32, norm))
        self.layer2 = nn.Sequential(Bottleneck(32, 64, norm, 2), Bottleneck(64, 64, norm))
        self.layer3 = nn.Sequential(Bottleneck(64, 96, norm, 2), Bottleneck(96, 96, norm))
        self.conv2 = nn.Conv2d(96, out_dim, 1)

    def forward(self, x):
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)


class ConvGRU(nn.Module):
    def __init__(self, hidden: int, inp: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def forward(self, h, x):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


class SmallUpdate(nn.Module):
    """RAFT's SmallUpdateBlock: SmallMotionEncoder, ConvGRU(96), FlowHead."""

    def __init__(self, corr_planes: int, hidden: int = 96, ctx: int = 64):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_planes, 96, 1)
        self.convf1 = nn.Conv2d(2, 64, 7, padding=3)
        self.convf2 = nn.Conv2d(64, 32, 3, padding=1)
        self.conv = nn.Conv2d(128, 80, 3, padding=1)
        self.gru = ConvGRU(hidden, 82 + ctx)
        self.fh1 = nn.Conv2d(hidden, 128, 3, padding=1)
        self.fh2 = nn.Conv2d(128, 2, 3, padding=1)

    def forward(self, net, inp, corr, flow):
        c = F.relu(self.convc1(corr))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        m = F.relu(self.conv(torch.cat([c, f], dim=1)))
        m = torch.cat([m, flow], dim=1)
        net = self.gru(net, torch.cat([inp, m], dim=1))
        return net, self.fh2(F.relu(self.fh1(net)))


class RaftSmallGray(nn.Module):
    """RAFT-small for grey images (feature encoder 128-d with instance norm, context
    encoder 160-d = 96 hidden + 64 context, all-pairs correlation with a 4-level pyramid,
    radius 3, ConvGRU update, bilinear x8 upsampling as RAFT-small does).

    left, right [B,1,H,W] (H, W multiples of 8; each normalised in-graph), flow_init
    [B,2,H/8,W/8] in input pixels -> flow [B,2,H,W] and flow_low [B,2,H/8,W/8] in input
    pixels, x_right = x_left + flow_x, y_right = y_left + flow_y."""

    def __init__(self, iters: int = 2, levels: int = 4, radius: int = 3):
        super().__init__()
        self.iters = iters
        self.levels = levels
        self.radius = radius
        self.fnet = SmallEncoder(128, norm=True)
        self.cnet = SmallEncoder(96 + 64, norm=False)
        self.update = SmallUpdate(levels * (2 * radius + 1) ** 2)
        r = radius
        d = torch.arange(-r, r + 1, dtype=torch.float32)
        # Window offsets (dx, dy) in the lookup's row-major order (dy outer, dx inner).
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        self.register_buffer("win_dx", dx.reshape(1, 1, -1))
        self.register_buffer("win_dy", dy.reshape(1, 1, -1))

    def _pyramid(self, f1, f2):
        b, c, h, w = f1.shape
        corr = torch.matmul(f1.reshape(b, c, h * w).transpose(1, 2), f2.reshape(b, c, h * w))
        corr = corr * (1.0 / float(c) ** 0.5)
        corr = corr.reshape(b * h * w, 1, h, w)
        pyr = [corr]
        for _ in range(self.levels - 1):
            corr = F.avg_pool2d(corr, 2, stride=2)
            pyr.append(corr)
        return pyr

    def _lookup(self, pyr, coords):
        """coords [B,2,h,w] (x, y) on the 1/8 grid -> [B, levels*(2r+1)^2, h, w]."""
        b = coords.shape[0]
        h = coords.shape[2]
        w = coords.shape[3]
        cx = coords[:, 0].reshape(b * h * w, 1, 1)
        cy = coords[:, 1].reshape(b * h * w, 1, 1)
        outs = []
        for lvl, corr in enumerate(pyr):
            s = 1.0 / (2**lvl)
            hl = torch.ones_like(corr[:1, :1, :, :1]).sum() + 0.0  # level height, in-graph
            wl = torch.ones_like(corr[:1, :1, :1, :]).sum() + 0.0
            x = cx * s + self.win_dx
            y = cy * s + self.win_dy
            # align_corners=True semantics of RAFT's bilinear_sampler: -1..1 spans 0..size-1
            # (a level one cell high or wide, below 64 input pixels, keeps a finite scale)
            gx = 2.0 * x / torch.clamp(wl - 1.0, min=1.0) - 1.0
            gy = 2.0 * y / torch.clamp(hl - 1.0, min=1.0) - 1.0
            grid = torch.stack([gx, gy], dim=-1)  # [BHW,1,K,2]
            v = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            outs.append(v.reshape(b, h, w, -1))
        out = torch.cat(outs, dim=-1)
        return out.permute(0, 3, 1, 2)

    def forward_all(self, left, right, flow_init):
        b = left.shape[0]
        x1 = _per_image_norm(left)
        x2 = _per_image_norm(right)
        f = self.fnet(torch.cat([x1, x2], dim=0))
        f1 = f[:b]
        f2 = f[b:]
        pyr = self._pyramid(f1, f2)
        c = self.cnet(x1)
        net = torch.tanh(c[:, :96])
        inp = F.relu(c[:, 96:])
        g = flow_init[:, :1]
        coords0 = torch.cat([_coords_x(g), _coords_y(g)], dim=1)
        flow = flow_init * 0.125  # 1/8-grid units
        preds = []
        for _ in range(self.iters):
            corr = self._lookup(pyr, coords0 + flow)
            net, delta = self.update(net, inp, corr, flow)
            flow = flow + delta
            preds.append(flow * 8.0)
        return preds

    def forward(self, left, right, flow_init):
        low = self.forward_all(left, right, flow_init)[-1]
        up = F.interpolate(low, scale_factor=8, mode="bilinear", align_corners=False)
        return up, low


# --------------------------------------------------------------------------------------
# Registry: the I/O contract of each model.

MODELS = {
    # The committed demosaicing CNNs export their learned parts (`parts`: the graph is
    # parts_view(model), the cube is cube_from_parts of its outputs); training and the
    # cube contract of other models use forward().
    "demosaic_vis16": dict(
        make=lambda: GuidedDetailDemosaic(4, c=32, blocks=4),
        inputs=["mosaic", "ppi"],
        outputs=["residual", "detail_gate"],
        parts=True,
        n=4,
    ),
    "demosaic_nir25": dict(
        make=lambda: GuidedDetailDemosaic(5, c=32, blocks=4),
        inputs=["mosaic", "ppi"],
        outputs=["residual", "detail_gate"],
        parts=True,
        n=5,
    ),
    # Experimental, not committed (both lost to demosaic_nir25 on the held-out scenes; see
    # models/README.md): the guided variants, inputs mosaic and the edge's PPI; residual
    # over the steered WB/PPID blend, and over PPID itself.
    "demosaic_nir25_guided": dict(
        make=lambda: GuidedDemosaic(5, c=32, blocks=4),
        inputs=["mosaic", "ppi"],
        outputs=["cube"],
        n=5,
    ),
    "demosaic_nir25_guided_ppid": dict(
        make=lambda: GuidedDemosaic(5, c=32, blocks=4, steer=False),
        inputs=["mosaic", "ppi"],
        outputs=["cube"],
        n=5,
    ),
    "stereonet": dict(
        make=lambda: StereoNet(c=32, radius=16),
        inputs=["left", "right", "disp_init"],
        outputs=["disparity", "disparity_low"],
        down=4,
    ),
    "raft_gray": dict(
        make=lambda: RaftSmallGray(iters=2),
        inputs=["left", "right", "flow_init"],
        outputs=["flow", "flow_low"],
        down=8,
    ),
}


def make(name: str) -> nn.Module:
    return MODELS[name]["make"]()


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters() if p.requires_grad)
