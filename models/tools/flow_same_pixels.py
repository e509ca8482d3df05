"""End-point error of several pipeline runs on the pixels all of them mark valid.

`../shared/tools/score_fusion.py` scores each run over the pixels it marks valid, so two
disparity methods with different coverage are scored on different pixels. This scores
them on the same ones: for every frame of each scene, the pixels that every run's
`_mask.pgm` marks valid, with a finite `_flow.pfm`, that the simulator's `gt_flow.pfm`
sees (third channel > 0.5); the EPE is the mean |flow - gt_flow| there, VIS pixels.

    python models/tools/flow_same_pixels.py WORK RUN... [--scenes tissue,colorchecker]

reads `WORK/RUN/sim-SCENE/frame_*/gt_flow.pfm` (from the first run; every run's sim-SCENE
must be the same render) and `WORK/RUN/out-SCENE/frame_NNNNNN_{mask.pgm,flow.pfm}`, the
layouts `score_fusion.py` reads. Needs numpy and the readers of `../shared/tools/formats.py`.
"""
import argparse
import glob
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "..", "shared", "tools"))
from formats import read_pfm, read_pgm  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("work")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--scenes", default="tissue,colorchecker")
    a = ap.parse_args()
    for scene in a.scenes.split(","):
        frames = sorted(glob.glob(os.path.join(a.work, a.runs[0], f"sim-{scene}", "frame_*")))
        if not frames:
            sys.exit(f"{a.work}/{a.runs[0]}/sim-{scene}: no frame_* folders")
        for fdir in frames:
            name = os.path.basename(fdir)
            gt = read_pfm(os.path.join(fdir, "gt_flow.pfm"))
            common = gt[..., 2] > 0.5
            flows = []
            for run in a.runs:
                out = os.path.join(a.work, run, f"out-{scene}", name)
                flow = read_pfm(out + "_flow.pfm")
                if flow.shape != gt.shape:
                    sys.exit(f"{out}_flow.pfm: shape {flow.shape}, ground truth {gt.shape}")
                common &= (read_pgm(out + "_mask.pgm") > 0) & np.all(np.isfinite(flow[..., :2]), axis=2)
                flows.append(flow)
            epe = [float(np.mean(np.linalg.norm(gt[common, :2] - f[common, :2], axis=1))) for f in flows]
            print(
                f"{scene}/{name}: {common.mean():.3f} of the pixels; "
                + ", ".join(f"{run} {e:.4f} px" for run, e in zip(a.runs, epe))
            )


if __name__ == "__main__":
    main()
