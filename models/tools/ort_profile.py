"""Per-node time of one ONNX model in onnxruntime (its profiler), steady state: the first
two calls at a new size are left out (onnxruntime plans its memory then).

    .cache/venv/bin/python models/tools/ort_profile.py models/demosaic_vis16/model.onnx --size 1088x2048

Inputs are seeded uniform noise of [1, 1, H, W] for every input (the demosaicing models'
shape); prints the steady-state call time and the slowest nodes. Needs only onnxruntime and
numpy (the setup venv).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--size", default="1088x2048", help="HxW of every input")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args()
    h, w = (int(v) for v in a.size.split("x"))
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "ort")
    s = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).random((1, 1, h, w), dtype=np.float32)
    feeds = {i.name: x for i in s.get_inputs()}
    times = []
    for _ in range(a.runs):
        t = time.perf_counter()
        s.run(None, feeds)
        times.append(1e3 * (time.perf_counter() - t))
    events = json.load(open(s.end_profiling()))
    runs = sorted((e for e in events if e.get("name") == "model_run"), key=lambda e: e["ts"])
    t0, steady = runs[2]["ts"], a.runs - 2
    per_node = collections.defaultdict(float)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] >= t0:
            per_node[(e["args"]["op_name"], e["name"][: -len("_kernel_time")])] += e["dur"] / 1e3 / steady
    print(f"{a.model} at {h}x{w}, {a.threads} thread(s): calls {', '.join(f'{t:.0f}' for t in times)} ms; "
          f"nodes {sum(per_node.values()):.0f} ms per steady call")
    for (op, node), ms in sorted(per_node.items(), key=lambda kv: -kv[1])[: a.top]:
        print(f"{ms:8.1f} ms  {op:14s} {node}")


if __name__ == "__main__":
    main()
