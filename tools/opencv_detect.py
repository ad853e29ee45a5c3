#!/usr/bin/env python3
"""OpenCV chessboard detection for `parallax bench detect` (side-by-side reference).

Reads a JSON job on stdin: {"cols": C, "rows": R, "images": [path, ...]} (inner corners) and
writes JSON on stdout: {"opencv_version": v, "results": [{"image": path,
"classic": {"found": bool, "corners": [[u, v], ...], "ms": t},
"sb": {...}}]}. Classic = findChessboardCorners(ADAPTIVE_THRESH|NORMALIZE_IMAGE) +
cornerSubPix with a window sized to the squares (half-size ~ square/4, 2..5 px; a fixed
11x11 half-window pulls corners into neighbouring squares, see REFERENCE.md); SB =
findChessboardCornersSB(EXHAUSTIVE|ACCURACY); both on one thread (cv2.setNumThreads(1)),
each timed as the fastest of the job's "reps" calls (default 1). Coordinates: OpenCV's, pixel centres at
integers, as Parallax's.
"""
import json
import sys
import time

import cv2
import numpy as np


def classic(img, size):
    t0 = time.perf_counter()
    ok, c = cv2.findChessboardCorners(
        img, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        c = c.reshape(-1, 2)
        d = np.linalg.norm(np.diff(c.reshape(size[1], size[0], 2), axis=1), axis=2).min()
        half = int(max(2, min(5, round(d / 4))))
        c = cv2.cornerSubPix(img, c.reshape(-1, 1, 2), (half, half), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.001))
    ms = 1000 * (time.perf_counter() - t0)
    return {"found": bool(ok), "corners": c.reshape(-1, 2).tolist() if ok else [], "ms": ms}


def sb(img, size):
    t0 = time.perf_counter()
    ok, c = cv2.findChessboardCornersSB(
        img, size, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    ms = 1000 * (time.perf_counter() - t0)
    return {"found": bool(ok), "corners": c.reshape(-1, 2).tolist() if ok else [], "ms": ms}


def main():
    # One thread, as every detector in the bench: OpenCV's parallel_for would otherwise
    # spread findChessboardCornersSB over all cores.
    cv2.setNumThreads(1)
    job = json.load(sys.stdin)
    size = (int(job["cols"]), int(job["rows"]))
    out = []
    for path in job["images"]:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        # The fastest of `reps` calls counts, as for Parallax's detectors (a shared machine's
        # load only ever adds time).
        reps = max(1, int(job.get("reps", 1)))
        res = {}
        for key, fn in (("classic", classic), ("sb", sb)):
            runs = [fn(img, size) for _ in range(reps)]
            best = runs[0]
            best["ms"] = min(r["ms"] for r in runs)
            res[key] = best
        out.append({"image": path, **res})
    json.dump({"opencv_version": cv2.__version__, "results": out}, sys.stdout)


if __name__ == "__main__":
    main()
