#!/usr/bin/env python3
"""The peer a user would pick instead: OpenCV's findTransformECC (Euclidean, one thread)
on the frames of a recording, each against frame 0, inside the moving part's mask.

    ecc_peer.py FRAMES.tiff MASK.png TRUTH.csv

Prints one JSON line: frames, compute seconds per frame (median and mean, ECC calls only;
reading and converting the frames is not counted), and the angle error against truth.csv
(max and rms, millidegrees), so that speed is compared at a known accuracy.
"""
import csv
import json
import math
import statistics
import sys
import time

import cv2
import numpy as np


def main():
    frames_path, mask_path, truth_path = sys.argv[1:4]
    cv2.setNumThreads(1)
    ok, pages = cv2.imreadmulti(frames_path, flags=cv2.IMREAD_UNCHANGED)
    if not ok or not pages:
        sys.exit(f"ecc_peer: cannot read {frames_path}")
    frames = [p.astype(np.float32) for p in pages]
    mask = cv2.imread(mask_path, cv2.IMREAD_UNCHANGED)
    if mask is None:
        sys.exit(f"ecc_peer: cannot read {mask_path}")
    mask = (mask > 0).astype(np.uint8)
    with open(truth_path, newline="") as f:
        truth = {int(r["frame"]): float(r["angle_deg"]) for r in csv.DictReader(f)}
    h, w = frames[0].shape
    # ECC's Euclidean warp rotates about the image origin; the angle is the same about any
    # centre. Warm start from the previous frame, as a tracker would.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    warp = np.eye(2, 3, dtype=np.float32)
    times, angles = [], []
    for k in range(1, len(frames)):
        t0 = time.perf_counter()
        try:
            _, warp = cv2.findTransformECC(
                frames[0], frames[k], warp.copy(), cv2.MOTION_EUCLIDEAN, criteria, mask, 5
            )
        except cv2.error:
            warp = np.eye(2, 3, dtype=np.float32)
            times.append(time.perf_counter() - t0)
            continue
        times.append(time.perf_counter() - t0)
        if k in truth:
            angles.append((math.degrees(math.atan2(float(warp[1, 0]), float(warp[0, 0]))), truth[k]))
    # ECC's angle and the project's differ in sign convention (y down; which image is the
    # template): take the sign that fits, and say which
    sign = 1.0
    if angles:
        rms = lambda s: sum((s * a - t) ** 2 for a, t in angles)
        sign = 1.0 if rms(1.0) <= rms(-1.0) else -1.0
    errors = [sign * a - t for a, t in angles]
    out = {
        "frames": len(times),
        "width": w,
        "height": h,
        "ecc_s_per_frame_median": statistics.median(times),
        "ecc_s_per_frame_mean": statistics.fmean(times),
        "angle_err_max_mdeg": 1e3 * max(abs(e) for e in errors) if errors else None,
        "angle_err_rms_mdeg": 1e3 * math.sqrt(statistics.fmean(e * e for e in errors))
        if errors
        else None,
        "failed": len(times) - len(errors),
        "sign": sign,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
