"""Export a trained model to ONNX and write its golden tensors.

    python models/tools/export.py <model> --ckpt /tmp/ckpt/<model>.pt --out models/<model>

Writes OUT/model.onnx (TorchScript exporter, opset 17, dynamic batch/H/W, ir_version
<= 10, checked with onnx.checker and loaded by onnxruntime) and OUT/golden/input_<name>.npy,
output_<name>.npy (float32; a small fixed seeded input run through the exported model in
onnxruntime, compared with torch: max abs diff < 1e-4). A model with the parts contract
(``parts`` in nets.MODELS: outputs ``residual`` and ``detail_gate``) also gets
OUT/golden/cube.npy, nets.cube_from_parts of its outputs, which must equal the torch
model's cube within 1e-4. --ckpt takes a train.py checkpoint or an exported .onnx (to
re-export committed weights). Without --ckpt the untrained (seeded) initialisation is
exported, which is what the contract files need early.
Prints the onnxruntime time at --time-size (2 intra-op threads).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # numpy on one thread; torch uses set_num_threads(2)

import argparse
import json
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import nets  # noqa: E402

OPSET = 17
MAX_IR = 10


def golden_inputs(name: str, h: int | None = None, w: int | None = None) -> dict[str, np.ndarray]:
    """The fixed seeded inputs of the golden test (and of the timing, at other sizes)."""
    spec = nets.MODELS[name]
    rng = np.random.default_rng(12345)
    if name.startswith("demosaic"):
        n = spec["n"]
        h = h or (64 if n == 4 else 65)
        w = w or 80
        # A smooth scene plus texture, mosaicked: reflectance-like values in 0..1.2.
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        base = 0.5 + 0.3 * np.sin(xx / 7.0) * np.cos(yy / 9.0)
        gain = 0.6 + 0.6 * rng.random((n, n), dtype=np.float32)
        m = base * np.tile(gain, (h // n + 1, w // n + 1))[:h, :w]
        m = m + 0.05 * rng.standard_normal((h, w), dtype=np.float32)
        m = np.clip(m, 0.0, 1.3).astype(np.float32)[None, None]
        # The guide: the unrefined PPI (any plane is a valid input; parity is the point).
        g = nets.linear_ppi(torch.from_numpy(m), n).numpy()
        return {k: v for k, v in {"mosaic": m, "ppi": g}.items() if k in spec["inputs"]}
    h = h or 64
    w = w or 80
    d = spec["down"]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    tex = rng.random((h, w + 16), dtype=np.float32)
    tex = (tex + np.roll(tex, 1, 0) + np.roll(tex, 1, 1)) / 3.0
    disp = 6.0
    left = tex[:, 8 : 8 + w]
    # right(x) = left(x + disp): x_right = x_left - disp
    xr = np.clip(np.arange(w) + 8 - disp, 0, w + 15).astype(int)
    right = np.sqrt(np.clip(tex[:, xr], 0, 1))  # another tone curve (cross-spectral)
    low = np.full((1, 1, h // d, w // d), disp, np.float32)
    low += 0.5 * rng.standard_normal(low.shape).astype(np.float32)
    out = {"left": left[None, None].astype(np.float32), "right": right[None, None].astype(np.float32)}
    if name == "stereonet":
        out["disp_init"] = low
    else:
        flow = np.concatenate([-low, np.zeros_like(low)], axis=1)
        out["flow_init"] = flow.astype(np.float32)
    return out


def dynamic_axes(spec: dict) -> dict:
    ax = {}
    for io in spec["inputs"] + spec["outputs"]:
        ax[io] = {0: "batch", 2: f"h_{io}", 3: f"w_{io}"}
    return ax


def load(name: str, ckpt: str | None) -> torch.nn.Module:
    torch.manual_seed(0)
    m = nets.make(name)
    if ckpt and ckpt.endswith(".onnx"):
        import train

        train.load_init(m, ckpt)
    elif ckpt:
        sd = torch.load(ckpt, map_location="cpu", weights_only=False)
        m.load_state_dict(sd["model"] if "model" in sd else sd)
    return m.eval()


def ort_session(path: str, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def export(name: str, model: torch.nn.Module, path: str, example: dict | None = None, spec: dict | None = None) -> None:
    """Exports ``model`` with the I/O contract ``spec`` (default: the registry's entry for
    ``name``) to ``path``, traced on ``example`` (default: the golden inputs)."""
    import onnx

    spec = spec or nets.MODELS[name]
    ex = example if example is not None else golden_inputs(name)
    args = tuple(torch.from_numpy(ex[k]) for k in spec["inputs"])
    torch.onnx.export(
        nets.parts_view(model) if spec.get("parts") else model,
        args,
        path,
        input_names=spec["inputs"],
        output_names=spec["outputs"],
        dynamic_axes=dynamic_axes(spec),
        opset_version=OPSET,
        dynamo=False,
        do_constant_folding=True,
    )
    mp = onnx.load(path)
    if mp.ir_version > MAX_IR:
        mp.ir_version = MAX_IR
    mp.producer_name = "specfuse models/tools/export.py (torch.onnx TorchScript exporter)"
    mp.doc_string = f"specfuse {name}; see card.md beside this file"
    onnx.checker.check_model(mp, full_check=True)
    opsets = {o.domain or "ai.onnx": o.version for o in mp.opset_import}
    assert opsets.get("ai.onnx", 0) <= 20, opsets
    assert mp.ir_version <= MAX_IR, mp.ir_version
    onnx.save(mp, path)
    print(f"{name}: exported {path} opset {opsets} ir_version {mp.ir_version}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", choices=sorted(nets.MODELS))
    ap.add_argument("--ckpt", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--time-size", default=None, help="HxW for the onnxruntime timing")
    ap.add_argument("--time-runs", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(2)
    name = a.model
    spec = nets.MODELS[name]
    model = load(name, a.ckpt)
    os.makedirs(os.path.join(a.out, "golden"), exist_ok=True)
    path = os.path.join(a.out, "model.onnx")
    export(name, model, path)

    # Golden tensors: onnxruntime output of the exported file, compared with torch.
    sess = ort_session(path)
    ex = golden_inputs(name)
    outs = sess.run(spec["outputs"], ex)
    args = [torch.from_numpy(ex[k]) for k in spec["inputs"]]
    with torch.no_grad():
        ref = model(*args)
        if hasattr(model, "forward_reference"):
            # A graph written for speed must equal its plain form.
            plain = model.forward_reference(*args)
            gap = float((plain - ref).abs().max())
            print(f"{name}: max |forward - forward_reference| = {gap:.3g}")
            assert gap < 1e-5, gap
        cube = None
        if spec.get("parts"):
            # The parts and the fixed rest, from onnxruntime's outputs, must give the cube.
            cube = ref
            res, gate = (torch.from_numpy(o) for o in outs)
            gap = float((nets.cube_from_parts(*args, res, gate, spec["n"]) - cube).abs().max())
            print(f"{name}: max |cube_from_parts(onnxruntime) - forward| = {gap:.3g}")
            assert gap < 1e-4, gap
            ref = model.forward_parts(*args)
    if isinstance(ref, torch.Tensor):
        ref = (ref,)
    diff = 0.0
    for o, r, nm in zip(outs, ref, spec["outputs"]):
        assert o.shape == tuple(r.shape), (nm, o.shape, r.shape)
        diff = max(diff, float(np.abs(o - r.numpy()).max()))
    print(f"{name}: golden max |onnxruntime - torch| = {diff:.3g}")
    assert diff < 1e-4, diff
    for k, v in ex.items():
        np.save(os.path.join(a.out, "golden", f"input_{k}.npy"), np.ascontiguousarray(v, dtype=np.float32))
    for k, v in zip(spec["outputs"], outs):
        np.save(os.path.join(a.out, "golden", f"output_{k}.npy"), np.ascontiguousarray(v, dtype=np.float32))
    if cube is not None:
        np.save(os.path.join(a.out, "golden", "cube.npy"), np.ascontiguousarray(cube.numpy(), dtype=np.float32))

    info = {"golden_max_abs_diff": diff, "opset": OPSET, "exporter": "torch.onnx.export (TorchScript, dynamo=False)"}
    info["torch"] = torch.__version__.split("+")[0]
    import onnxruntime

    info["onnxruntime"] = onnxruntime.__version__
    info["shapes"] = {k: list(v.shape) for k, v in ex.items()}
    info["shapes"].update({k: list(v.shape) for k, v in zip(spec["outputs"], outs)})

    ts = a.time_size or {"demosaic_vis16": "1088x2048", "demosaic_nir25": "1085x2045"}.get(name, "544x1024")
    h, w = (int(v) for v in ts.split("x"))
    big = golden_inputs(name, h, w)
    sess.run(spec["outputs"], big)  # warm-up
    times = []
    for _ in range(a.time_runs):
        t0 = time.perf_counter()
        sess.run(spec["outputs"], big)
        times.append(time.perf_counter() - t0)
    info["ort_ms"] = {"size": ts, "threads": 2, "median": 1000 * float(np.median(times)), "min": 1000 * float(min(times))}
    print(f"{name}: onnxruntime {ts}, 2 threads: median {info['ort_ms']['median']:.1f} ms, min {info['ort_ms']['min']:.1f} ms")
    with open(os.path.join(a.out, "export.json"), "w") as f:
        json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
