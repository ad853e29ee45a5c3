#!/usr/bin/env python3
"""Reference tag detectors on AprilGrid renders, for `parallax bench detect`.

Reads a JSON job on stdin: {"images": [path, ...], "reps": n, "method": m} and writes JSON on
stdout: {"results": [{"image": path, "ms": t, "tags": [{"id": i, "corners": [[u, v] x 4]}]}]}.
Methods:
  "aruco-apriltag": OpenCV aruco, DICT_APRILTAG_36h11, markerBorderBits=2 (Kalibr tags have a
                    2-cell black border), CORNER_REFINE_APRILTAG (AprilTag 2's quad fitting);
  "aruco-subpix":   the same with CORNER_REFINE_SUBPIX (window 3), as ../shared/bench/real uses;
  "apriltag3":      the C AprilTag 3 library (python3-apriltag), tag36h11, decimate 1 — its
                    compiled family has a 1-cell border, so it cannot decode Kalibr's tags.
Every method on one thread, each image timed as the fastest of `reps` calls. AprilTag 3 and
OpenCV's AprilTag refinement put (0.5, 0.5) at the centre of the top-left pixel: their corners
are shifted by -0.5 px; aruco's sub-pixel corners are already in Parallax's convention (pixel
centres at integers).
"""
import json
import sys
import time

import cv2


def aruco_detector(refine):
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    p = cv2.aruco.DetectorParameters_create()  # OpenCV 4.6 API (ArucoDetector is 4.7+)
    p.markerBorderBits = 2
    if refine == "apriltag":
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    else:
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.cornerRefinementWinSize = 3

    # CORNER_REFINE_APRILTAG returns AprilTag's convention ((0.5, 0.5) = centre of the top-left
    # pixel): measured on these renders, -0.5 px takes its corner RMS from 0.47 to 0.11 px.
    shift = -0.5 if refine == "apriltag" else 0.0

    def run(img):
        cs, ids, _ = cv2.aruco.detectMarkers(img, d, parameters=p)
        if ids is None:
            return []
        return [(int(i), [[float(u) + shift, float(v) + shift] for u, v in c.reshape(4, 2)])
                for c, i in zip(cs, ids.ravel())]
    return run


def apriltag3_detector():
    from apriltag import apriltag
    det = apriltag("tag36h11", threads=1, maxhamming=2, decimate=1.0)

    def run(img):
        return [(int(t["id"]), [[float(u) - 0.5, float(v) - 0.5] for u, v in t["lb-rb-rt-lt"]])
                for t in det.detect(img)]
    return run


def main():
    cv2.setNumThreads(1)
    job = json.load(sys.stdin)
    reps = max(1, int(job.get("reps", 1)))
    method = job.get("method", "aruco-apriltag")
    if method == "apriltag3":
        run = apriltag3_detector()
    else:
        run = aruco_detector("apriltag" if method == "aruco-apriltag" else "subpix")
    out = []
    for path in job["images"]:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        best, found = None, []
        for _ in range(reps):
            t0 = time.perf_counter()
            found = run(img)
            dt = (time.perf_counter() - t0) * 1e3
            best = dt if best is None else min(best, dt)
        out.append({"image": path, "ms": best,
                    "tags": [{"id": i, "corners": c} for i, c in found]})
    json.dump({"results": out}, sys.stdout)


if __name__ == "__main__":
    main()
