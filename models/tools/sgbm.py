"""OpenCV SGBM as the reference disparity method of `cargo xtask bench`.

Reads the grey pairs that `specfuse-edge eval disparity --save DIR` wrote
(`<pair>_left.png`, `<pair>_right.png`, `<pair>.maxdisp`) and writes `<pair>.pfm`
(Middlebury PFM: little-endian, rows bottom to top, +inf where SGBM gives no value) for
`--score sgbm=DIR`. Bench-only: needs opencv-python-headless and numpy (the bench venv
`.cache/bench-venv`, from models/tools/requirements-bench.txt).

Settings: OpenCV's recommended SGBM for grey images: blockSize 5, P1 = 8*bs^2,
P2 = 32*bs^2, uniquenessRatio 10, speckle filter 100 px / 2, MODE_SGBM_3WAY,
numDisparities = maxdisp rounded up to a multiple of 16.
"""
import glob
import os
import sys
import time

import cv2
import numpy as np


def write_pfm(path, d):
    h, w = d.shape
    with open(path, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1\n".encode())
        f.write(np.ascontiguousarray(d[::-1]).astype("<f4").tobytes())


def main(folder):
    lefts = sorted(glob.glob(os.path.join(folder, "*_left.png")))
    if not lefts:
        sys.exit(f"{folder}: no *_left.png (run specfuse-edge eval disparity --save {folder})")
    times = []
    for lp in lefts:
        stem = lp[: -len("_left.png")]
        left = cv2.imread(lp, cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(stem + "_right.png", cv2.IMREAD_GRAYSCALE)
        maxd = float(open(stem + ".maxdisp").read())
        nd = max(16, int(np.ceil(maxd / 16.0)) * 16)
        bs = 5
        sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=nd, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
            disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        t = time.perf_counter()
        d = sgbm.compute(left, right).astype(np.float32) / 16.0
        times.append((time.perf_counter() - t) * 1e3)
        d[d < 0] = np.inf
        write_pfm(stem + ".pfm", d)
    print(f"sgbm.py: {len(lefts)} pairs, median {np.median(times):.0f} ms per pair (OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads)")


if __name__ == "__main__":
    main(sys.argv[1])
