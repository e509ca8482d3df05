#!/usr/bin/env python3
"""OpenCV's single-camera calibration on a checkerboard set, beside specfuse's.

For `cargo xtask bench-calib`: runs OpenCV's calibrateCamera (FIX_ASPECT_RATIO, five
coefficients: OpenCV's `calibration` sample) on
  - OpenCV's own corners: findChessboardCorners, then cornerSubPix with several
    half-windows (the sample uses winSize (11, 11), a 23x23 window), and
    findChessboardCornersSB;
  - specfuse's corners, read from `specfuse-edge calibrate`'s report.json (views[].corners_px);
and prints one table with specfuse's own numbers from the report, so the spread of
OpenCV's result over its own corner settings can be read against the gap between the two.

usage: opencv_calibration.py --images 'DIR/left*.jpg' --cols 9 --rows 6 --square-mm 25
                             --report report.json --side left [--reference 535.92]
"""
import argparse
import glob
import json
import sys

import cv2
import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", required=True)
    ap.add_argument("--cols", type=int, required=True)
    ap.add_argument("--rows", type=int, required=True)
    ap.add_argument("--square-mm", type=float, required=True)
    ap.add_argument("--report", required=True)
    ap.add_argument("--side", default="left")
    ap.add_argument("--reference", type=float, help="published fx to show deviations from")
    a = ap.parse_args()

    files = sorted(glob.glob(a.images))
    if not files:
        sys.exit(f"opencv_calibration.py: no image matches {a.images}")
    pattern = (a.cols, a.rows)
    obj = np.zeros((a.cols * a.rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0 : a.cols, 0 : a.rows].T.reshape(-1, 2) * a.square_mm
    images = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]
    size = images[0].shape[::-1]

    def calibrate(corners):
        K = np.eye(3)
        rms, K, d, _, _ = cv2.calibrateCamera(
            [obj] * len(corners), corners, size, K, None, flags=cv2.CALIB_FIX_ASPECT_RATIO
        )
        return rms, K[0, 0], K[0, 2], K[1, 2], d.ravel()

    rows = []

    def classic(half):
        out = []
        for g in images:
            ok, c = cv2.findChessboardCorners(
                g, pattern, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not ok:
                continue
            if half:
                crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
                cv2.cornerSubPix(g, c, (half, half), (-1, -1), crit)
            out.append(c)
        return out

    for half in [0, 3, 5, 7, 9, 11]:
        c = classic(half)
        label = f"OpenCV corners, cornerSubPix winSize ({half},{half})" if half else "OpenCV corners, no cornerSubPix"
        if half == 11:
            label += " (the sample's)"
        rows.append((label, len(c), *calibrate(c)))
    sb = []
    for g in images:
        ok, c = cv2.findChessboardCornersSB(g, pattern, cv2.CALIB_CB_ACCURACY)
        if ok:
            sb.append(c.astype(np.float32))
    rows.append(("OpenCV corners, findChessboardCornersSB", len(sb), *calibrate(sb)))

    r = json.load(open(a.report))
    side = r[a.side]
    ours = [np.array(v["corners_px"], np.float32).reshape(-1, 1, 2) for v in side["views"]]
    rows.append(("specfuse corners, OpenCV calibrateCamera", len(ours), *calibrate(ours)))
    sc = side["single_camera"]
    rows.append(("specfuse corners, specfuse single camera", side["views_used"], side["rms_px"], sc["fx"], sc["cx"], sc["cy"], np.array(sc["dist"])))
    rows.append(("specfuse, after the joint stereo refinement (stereo RMS)", side["views_used"], r["stereo"]["rms_px"], side["fx"], side["cx"], side["cy"], np.array(side["dist"])))

    print(f"\n{a.side} images {a.images}: {len(files)} files, {size[0]}x{size[1]}, FIX_ASPECT_RATIO, k1 k2 p1 p2 k3\n")
    ref = f" | fx vs {a.reference}" if a.reference else ""
    print(f"| corners, solver | views | RMS px | fx px{ref} | cx | cy | k1 | k2 | k3 |")
    print("|---|---|---|---|" + ("---|" if a.reference else "") + "---|---|---|---|---|")
    for label, n, rms, fx, cx, cy, d in rows:
        dev = f" | {(fx / a.reference - 1) * 100:+.2f} %" if a.reference else ""
        print(f"| {label} | {n} | {rms:.3f} | {fx:.2f}{dev} | {cx:.2f} | {cy:.2f} | {d[0]:.4f} | {d[1]:.4f} | {d[4]:.4f} |")


if __name__ == "__main__":
    main()
