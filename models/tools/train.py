"""Train one of specfuse's networks on CPU within a time budget.

    python models/tools/train.py <model> --data DIR [DIR...] --out models/<model> \
        --minutes M --seed S [--ckpt /tmp/ckpt/<model>.pt]

Seeded (torch.manual_seed, numpy Generator, deterministic data order); the last 10 % of
each dataset folder is held out for validation. The budget counts this process's CPU
time / 2 by default (--clock cpu: the wall time of an idle 2-core machine, so other jobs
on the machine do not shorten training); --clock wall counts wall time. Logs the
training loss about every 30 s, validates about every 60 s and keeps the best checkpoint
(by validation loss) in --ckpt, outside the repository. Writes OUT/train.json (arguments,
data, wall and CPU time, steps, best validation loss, machine). The step count depends
on the machine's speed; --max-steps makes a run reproducible step for step.

torch is developer-only: CI never runs this.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # numpy on one thread; torch uses set_num_threads(2)

import argparse
import json
import math
import platform
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import nets  # noqa: E402


def machine() -> str:
    return f"{os.cpu_count()}-core {platform.machine()} CPU, torch {torch.__version__.split('+')[0]} CPU"


def small_meta(meta: dict) -> dict:
    """The dataset's meta.json without its long per-scene lists."""
    return {k: v for k, v in meta.items() if len(json.dumps(v)) < 2000}


def charbonnier(x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    return torch.sqrt(x * x + eps * eps) - eps


def lr_at(frac: float, base: float) -> float:
    """Linear warm-up over the first 3 %, cosine decay to 5 % at the end (by wall time)."""
    if frac < 0.03:
        return base * (0.1 + 0.9 * frac / 0.03)
    f = min(1.0, (frac - 0.03) / 0.97)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * f)))


# --------------------------------------------------------------------------------------
# Demosaic


def demosaic_task(a, model):
    n = nets.MODELS[a.model]["n"]
    if a.data:
        ds = D.DemosaicData(a.data, need_ppi="ppi" in nets.MODELS[a.model]["inputs"])
        b = ds.cube[0].shape[1]
        assert b == n * n, f"{a.data}: {b} bands, the model wants {n * n}"
        p = ds.mosaic[0].shape[-1]
        assert p % n == 0 and ds.mosaic[0].shape[-2] % n == 0, "patch size must be a multiple of the pattern"
    else:
        print("train: no --data: synthetic development data")
        m, c = D.synthetic_demosaic(n, 400, 16 * n, a.seed)

        g = nets.linear_ppi(torch.from_numpy(m), n).numpy()

        class _Syn(D.DemosaicData):
            def __init__(self):
                self.mosaic, self.ppi, self.cube = [m], [g], [c]
                tr, va = D.split(len(m))
                self.train = [(0, i) for i in tr]
                self.val = [(0, i) for i in va]

        ds = _Syn()
    rng = np.random.default_rng(a.seed)
    order: list = []

    def next_batch():
        nonlocal order
        if len(order) < a.batch:
            order = order + [ds.train[j] for j in rng.permutation(len(ds.train))]
        items, order = order[: a.batch], order[a.batch :]
        return ds.batch(items)

    guided = "ppi" in nets.MODELS[a.model]["inputs"]

    def run(mos, ppi):
        return model(mos, ppi) if guided else model(mos)

    def step_loss(batch):
        mos, ppi, cube = batch
        return charbonnier(run(mos, ppi) - cube).mean()

    def validate():
        model.eval()
        tot, psnr, cnt = 0.0, 0.0, 0
        with torch.no_grad():
            for i in range(0, len(ds.val), 32):
                mos, ppi, cube = ds.batch(ds.val[i : i + 32])
                out = run(mos, ppi)
                tot += float((out - cube).abs().mean(dim=(1, 2, 3)).sum())
                mse = ((out - cube) ** 2).mean(dim=(1, 2, 3)).clamp_min(1e-12)
                psnr += float((-10 * torch.log10(mse)).sum())
                cnt += mos.shape[0]
        model.train()
        return tot / cnt, {"val_l1": tot / cnt, "val_psnr_db": psnr / cnt}

    return next_batch, step_loss, validate, {"train": len(ds.train), "val": len(ds.val)}


# --------------------------------------------------------------------------------------
# Stereo (stereonet, raft_gray)


def stereo_val_set(sdata, r: int, seed: int, n_synth: int, h: int, w: int, n_real: int) -> list[dict]:
    """Fixed validation samples: n_real held-out hil-sim pairs per folder (evenly spread
    over its validation split; full size, cropped to multiples of 8) and n_synth synthetic
    pairs; inits drawn with a fixed seed, cycling warm / offset / const. (evaluate.py
    scores the whole validation split.)"""
    rng = np.random.default_rng(seed + 999)
    out = []
    modes = ["warm", "offset", "const"]
    j = 0
    if sdata is not None:
        for k, s in enumerate(sdata.sets):
            idx = s["val"]
            if len(idx) > n_real:
                idx = [idx[j] for j in np.linspace(0, len(idx) - 1, n_real).round().astype(int)]
            for i in idx:
                smp = sdata.get(k, i)
                hh, ww = smp["left"].shape
                hh, ww = hh // 8 * 8, ww // 8 * 8
                smp = {q: v[:hh, :ww] for q, v in smp.items()}
                smp["init"] = D.make_init(smp["disp"], r, rng, modes[j % 3])
                smp["set"] = s["name"]
                j += 1
                out.append(smp)
    for i in range(n_synth):
        smp = D.synthetic_stereo(seed + 5000, i, h, w)
        smp["init"] = D.make_init(smp["disp"], r, rng, modes[j % 3])
        smp["set"] = "synthetic"
        j += 1
        out.append(smp)
    return out


def stereo_forward(a, model, left, right, init):
    """All predictions (input-pixel disparity, full resolution and low) for the loss."""
    if a.model == "stereonet":
        up, low, pre = model.forward_train(left, right, init)
        return [(up, 1.0)], [(low, 0.5), (pre, 0.3)]
    flow_init = torch.cat([-init, torch.zeros_like(init)], dim=1)
    preds = model.forward_all(left, right, flow_init)
    n = len(preds)
    full, low = [], []
    for i, p in enumerate(preds):
        g = 0.8 ** (n - 1 - i)
        full.append((F.interpolate(p, scale_factor=8, mode="bilinear", align_corners=False), g))
    return full, low


def stereo_task(a, model):
    r = nets.MODELS[a.model]["down"]
    h, w = (int(v) for v in a.crop.split("x"))
    sdata = D.StereoData(a.data) if a.data else None
    if sdata is None:
        print("train: no --data: synthetic pairs only")
    batcher = D.StereoBatcher(sdata, h, w, r, a.seed, a.synth_frac)
    val = stereo_val_set(sdata, r, a.seed, a.val_synth, h, w, a.val_real)

    def loss_on(pred, disp, valid):
        """pred is disparity [B,1,h,w] (stereonet) or flow [B,2,h,w] (raft: -disp, 0)."""
        if pred.shape[1] == 2:
            gt = torch.cat([-disp, torch.zeros_like(disp)], dim=1)
            v = valid.expand_as(pred)
        else:
            gt, v = disp, valid
        e = F.smooth_l1_loss(pred, torch.nan_to_num(gt), reduction="none")
        return (e * v).sum() / v.sum().clamp_min(1)

    def step_loss(batch):
        full, low = stereo_forward(a, model, batch["left"], batch["right"], batch["init"])
        disp, valid = batch["disp"], batch["valid"].float()
        loss = sum(g * loss_on(p, disp, valid) for p, g in full)
        if low:
            dl = F.avg_pool2d(torch.nan_to_num(disp) * valid, r) / F.avg_pool2d(valid, r).clamp_min(1e-6)
            vl = (F.avg_pool2d(valid, r) > 0.999).float()
            loss = loss + sum(g * loss_on(p, dl, vl) for p, g in low)
        return loss

    def validate():
        model.eval()
        epe, cnt = [], 0
        with torch.no_grad():
            for s in val:
                bt = D.collate([s])
                if a.model == "stereonet":
                    d = model(bt["left"], bt["right"], bt["init"])[0]
                else:
                    fi = torch.cat([-bt["init"], torch.zeros_like(bt["init"])], 1)
                    d = -model(bt["left"], bt["right"], fi)[0][:, :1]
                v = bt["valid"]
                if v.sum() > 0:
                    epe.append(float((d - torch.nan_to_num(bt["disp"])).abs()[v].mean()))
        model.train()
        m = float(np.mean(epe))
        return m, {"val_epe_px": m}

    return (lambda: batcher.batch(a.batch)), step_loss, validate, {
        "val_samples": len(val),
        "train_real": len(batcher.pool),
        "synth_frac": batcher.synth_frac,
        "crop": a.crop,
    }


# --------------------------------------------------------------------------------------


def load_init(model: torch.nn.Module, path: str) -> None:
    """Starts from the weights of a checkpoint (train.py's .pt) or of an exported model
    (.onnx: its initialisers carry the state-dict names), e.g. to fine-tune a committed
    model. Every weight of the model must come from the source with its shape: an export
    that folded a weight into another constant (the demosaicing CNNs' transposed
    convolutions) cannot seed training; use its train.py checkpoint."""
    if path.endswith(".onnx"):
        import onnx
        from onnx import numpy_helper

        init = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in onnx.load(path).graph.initializer}
        # An ONNX file also holds constants that are not weights: only the model's names count.
        src = {k: v for k, v in init.items() if k in model.state_dict()}
        unfold_demosaic_export(model, init, src)
    else:
        src = torch.load(path, map_location="cpu", weights_only=False)["model"]
    own = model.state_dict()
    # Parameters that an extension adds to a seeding architecture start from their init
    # (chosen so that the extension is the seeding model, e.g. nets.GuidedDetailDemosaic).
    for k in getattr(model, "fresh", ()):
        src.setdefault(k, own[k])
    if hasattr(model, "adapt_init"):
        model.adapt_init(src)
    missing = [k for k in own if k not in src]
    extra = [k for k in src if k not in own]
    bad = [k for k in src if k in own and tuple(src[k].shape) != tuple(own[k].shape)]
    if missing or extra or bad:
        raise SystemExit(
            f"train: {path} does not hold this model's weights (missing {missing[:5]}, unexpected {extra[:5]}, "
            f"other shapes {bad[:5]}): start from a train.py checkpoint of the same architecture"
        )
    model.load_state_dict(src)
    print(f"train: initialised {len(src)} tensors from {path}")
    if path.endswith(".onnx"):
        check_against_golden(model, path)


def unfold_demosaic_export(model: torch.nn.Module, init: dict, src: dict) -> None:
    """The demosaicing CNNs' export folds weights into constants (nets.deconv_as_conv_shuffle):
    ``up1`` (ConvTranspose2d(C, B, k=n, stride=n)) became a 1x1 Conv weight [B*n*n, C, 1, 1]
    (``W.permute(1, 2, 3, 0).reshape``) and a bias tiled from [B, 1]; the fixed weighted
    bilinear kernel is a buffer the model rebuilds itself. Recovers them into ``src``."""
    own = model.state_dict()
    if "up1.weight" not in own or "up1.weight" in src:
        return
    cin, cout, r, _ = own["up1.weight"].shape
    convs = [v for k, v in init.items() if k.startswith("onnx::Conv") and tuple(v.shape) == (cout * r * r, cin, 1, 1)]
    tiles = [v for k, v in init.items() if k.startswith("onnx::Tile") and tuple(v.shape) == (cout, 1)]
    if len(convs) == 1 and len(tiles) == 1:
        src["up1.weight"] = convs[0].reshape(cout, r, r, cin).permute(3, 0, 1, 2).contiguous()
        src["up1.bias"] = tiles[0][:, 0].contiguous()
    for k, _ in model.named_buffers():
        src.setdefault(k, own[k])


def check_against_golden(model: torch.nn.Module, path: str) -> None:
    """The weights read back from an export must reproduce its golden tensors (golden/ beside
    the .onnx, written by export.py), else the reading is wrong."""
    import glob

    gold = os.path.join(os.path.dirname(path), "golden")
    ins = sorted(glob.glob(os.path.join(gold, "input_*.npy")))
    outs = sorted(glob.glob(os.path.join(gold, "output_*.npy")))
    if not ins or not outs:
        return
    import inspect

    args = {}
    for name in inspect.signature(model.forward).parameters:
        f = os.path.join(gold, f"input_{name}.npy")
        if os.path.exists(f):
            args[name] = torch.from_numpy(np.load(f))
        elif name == "ppi" and "mosaic" in args:
            # A model extended by a guide input, seeded from one without it: the guide's
            # weights start at zero, so any plane reproduces the golden output.
            args[name] = nets.linear_ppi(args["mosaic"], model.n)
        else:
            raise SystemExit(f"train: {gold} has no input_{name}.npy for this model")
    with torch.no_grad():
        y = model(*args.values())
    y = y[0] if isinstance(y, (tuple, list)) else y
    # A model exported with the parts contract keeps the cube its parts give in cube.npy.
    want = os.path.join(gold, "cube.npy")
    want = want if os.path.exists(want) else outs[0]
    err = float((y - torch.from_numpy(np.load(want))).abs().max())
    if err > 1e-4:
        raise SystemExit(f"train: the weights read from {path} miss its golden output by {err:.2e}")
    print(f"train: the weights read from {path} reproduce its golden output (max |diff| {err:.1e})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", choices=sorted(nets.MODELS))
    ap.add_argument("--data", nargs="*", default=[])
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt", default=None, help="default /tmp/ckpt/<model>.pt")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--crop", default=None, help="stereo training crop HxW (stereonet 128x256, raft_gray 96x192)")
    ap.add_argument("--synth-frac", type=float, default=0.5, help="share of synthetic stereo pairs")
    ap.add_argument("--val-synth", type=int, default=8, help="synthetic validation pairs (stereo)")
    ap.add_argument("--val-real", type=int, default=10, help="validation pairs per stereo folder")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument(
        "--clock",
        choices=["wall", "cpu"],
        default="cpu",
        help="budget in this process's CPU time / 2 (default), or in wall time. CPU time / 2 is the wall time of an otherwise idle "
        "2-core machine: fair when other jobs share the machine",
    )
    ap.add_argument("--max-wall-minutes", type=float, default=None, help="with --clock cpu: stop at this wall time")
    ap.add_argument("--init-ckpt", default=None, help="start from these weights (train.py checkpoint or exported .onnx)")
    ap.add_argument("--log-s", type=float, default=30.0)
    ap.add_argument("--val-s", type=float, default=None, help="validation interval (default 60 s, stereo 150 s)")
    a = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    demosaic = a.model.startswith("demosaic")
    a.batch = a.batch or {"stereonet": 4, "raft_gray": 2}.get(a.model, 16)
    a.crop = a.crop or {"raft_gray": "96x192"}.get(a.model, "128x256")
    a.val_s = a.val_s or (60.0 if demosaic else 150.0)
    lr = a.lr or {"stereonet": 8e-4, "raft_gray": 4e-4}.get(a.model, 1e-3)
    ckpt = a.ckpt or f"/tmp/ckpt/{a.model}.pt"
    os.makedirs(os.path.dirname(ckpt), exist_ok=True)
    os.makedirs(a.out, exist_ok=True)

    model = nets.make(a.model)
    if a.init_ckpt:
        load_init(model, a.init_ckpt)
    model.train()
    print(f"train {a.model}: {nets.n_params(model)} parameters, {machine()}, seed {a.seed}, budget {a.minutes} min")
    next_batch, step_loss, validate, info = (demosaic_task if demosaic else stereo_task)(a, model)
    print(f"train {a.model}: data {a.data or 'synthetic'} {info}")
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)

    budget = a.minutes * 60.0
    t0 = time.time()
    t_log = t_val = t0
    step = 0
    run_loss, run_n = 0.0, 0
    best = float("inf")
    best_info: dict = {}
    log = []

    def do_val(final=False):
        nonlocal best, best_info
        tv = time.time()
        v, vi = validate()
        el = time.time() - t0
        rec = {"step": step, "elapsed_s": round(el, 1), **{k: round(x, 5) for k, x in vi.items()}}
        log.append(rec)
        if v < best:
            best = v
            best_info = rec
            torch.save({"model": model.state_dict(), "step": step, "val": vi, "seed": a.seed, "model_name": a.model}, ckpt)
        print(f"  val step {step} {el:.0f}s: {vi} (best {best:.4f}; {time.time() - tv:.1f}s)", flush=True)

    c0 = time.process_time()

    def spent() -> float:
        if a.clock == "cpu":
            return (time.process_time() - c0) / 2.0
        return time.time() - t0

    while True:
        el = spent()
        if el >= budget or (a.max_steps is not None and step >= a.max_steps):
            break
        if a.max_wall_minutes is not None and time.time() - t0 >= a.max_wall_minutes * 60:
            break
        frac = el / budget if a.max_steps is None else step / a.max_steps
        if a.max_wall_minutes is not None:  # the schedule ends by whichever limit comes first
            frac = max(frac, (time.time() - t0) / (a.max_wall_minutes * 60))
        for g in opt.param_groups:
            g["lr"] = lr_at(frac, lr)
        batch = next_batch()
        loss = step_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        run_loss += float(loss.detach())
        run_n += 1
        now = time.time()
        if now - t_log >= a.log_s:
            print(f"step {step} {now - t0:.0f}s lr {opt.param_groups[0]['lr']:.2e} loss {run_loss / run_n:.5f}", flush=True)
            log.append({"step": step, "elapsed_s": round(now - t0, 1), "train_loss": round(run_loss / run_n, 6)})
            run_loss, run_n = 0.0, 0
            t_log = now
        if now - t_val >= a.val_s:
            do_val()
            t_val = time.time()
    do_val(final=True)
    wall = time.time() - t0
    rec = {
        "model": a.model,
        "parameters": nets.n_params(model),
        "seed": a.seed,
        "init": a.init_ckpt,
        "data": [{"dir": d, "meta": small_meta(D.load_meta(d))} for d in a.data],
        "data_info": info,
        "minutes_budget": a.minutes,
        "clock": a.clock,
        "wall_s": round(wall, 1),
        "cpu_s": round(time.process_time() - c0, 1),
        "steps": step,
        "batch": a.batch,
        "lr": lr,
        "best": best_info,
        "machine": machine(),
        "ckpt": ckpt,
        "log": log,
    }
    with open(os.path.join(a.out, "train.json"), "w") as f:
        json.dump(rec, f, indent=1)
    print(f"train {a.model}: {step} steps in {wall:.0f}s wall ({time.process_time() - c0:.0f} CPU s), best {best_info}; checkpoint {ckpt}")


if __name__ == "__main__":
    main()
