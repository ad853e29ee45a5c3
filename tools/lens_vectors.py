#!/usr/bin/python3
"""Reference projections for Parallax's lens models, from mrcal and OpenCV.

Writes calib/tests/data/lens_vectors.json, read by calib/tests/lens_vectors.rs. The Rust test
needs neither mrcal nor OpenCV; rerun this script only to change the vectors.

  apt-get install -y mrcal python3-mrcal python3-opencv
  /usr/bin/python3 tools/lens_vectors.py

For each case (a model, its intrinsics and an image size) it builds camera-frame points:
  * a pixel grid over the whole image (corners and edges included), unprojected with the
    reference and placed at varied depths;
  * seeded random directions inside the image's field (up to the widest corner angle);
  * the optical axis and points just off it;
then records the reference projection of every point, and the reference unprojection (unit
rays) of the pixel grid.

mrcal models go through mrcal.project / mrcal.unproject. KB4 (not in mrcal) goes through
cv2.fisheye.projectPoints and cv2.fisheye.undistortPoints, which divide by z, so KB4 cases keep
z > 0 (θ < 90°).
"""

import json
import os
import sys

import numpy as np

import cv2
import mrcal

SEED = 20240601
GRID = (9, 7)
N_RANDOM = 40
# Convergence threshold for cv2.fisheye.undistortPoints (OpenCV flags points that miss it as
# (-1e6, -1e6) and the script drops them); OpenCV compares it with its θ step.
KB4_UNDISTORT_EPS = 1e-14
# cv2.fisheye works with x/z: KB4 vectors stay below 88° off axis.
KB4_MAX_THETA = np.radians(88.0)

CASES = [
    # name, model, intrinsics, width, height
    ("pinhole_mono", "LENSMODEL_PINHOLE", [1800.0, 1801.5, 958.2, 542.7], 1920, 1080),
    ("pinhole_f20000", "LENSMODEL_PINHOLE", [20000.0, 20000.0, 2047.5, 1499.5], 4096, 3000),
    ("pinhole_f50", "LENSMODEL_PINHOLE", [50.0, 50.5, 319.5, 239.5], 640, 480),
    ("opencv4_warp", "LENSMODEL_OPENCV4",
     [1500.0, 1500.0, 1023.5, 767.5, -0.08, 0.03, 0.0001, 0.0002], 2048, 1536),
    ("opencv4_barrel", "LENSMODEL_OPENCV4",
     [900.0, 901.0, 1023.5, 767.5, -0.28, 0.07, 0.0005, -0.0004], 2048, 1536),
    ("opencv5_f20000", "LENSMODEL_OPENCV5",
     [20000.0, 20001.0, 2047.5, 1499.5, -0.3, 2.0, 0.0002, -0.0001, -5.0], 4096, 3000),
    ("opencv5_mono", "LENSMODEL_OPENCV5",
     [1300.0, 1300.5, 1031.4, 762.8, -0.2, 0.05, 0.0004, -0.0003, -0.004], 2048, 1536),
    ("opencv8_mono", "LENSMODEL_OPENCV8",
     [1300.0, 1300.5, 1031.4, 762.8, -0.25, 0.08, 0.0004, -0.0003, -0.008, 0.05, 0.005,
      0.0005], 2048, 1536),
    ("opencv8_huge59pct", "LENSMODEL_OPENCV8",
     [1000.0, 1000.0, 1020.0, 770.0, 0.25, 0.01, 0.001, -0.0008, 0.0, 0.7, 0.03, 0.0],
     2048, 1536),
    ("opencv8_f50", "LENSMODEL_OPENCV8",
     [50.0, 50.0, 79.5, 59.5, 0.2, 0.01, 0.001, 0.0005, 0.0, 0.5, 0.02, 0.0], 160, 120),
    ("opencv12_mono", "LENSMODEL_OPENCV12",
     [1300.0, 1300.5, 1031.4, 762.8, -0.25, 0.08, 0.0004, -0.0003, -0.008, 0.05, 0.005,
      0.0005, 0.001, -0.0005, 0.0008, 0.0002], 2048, 1536),
    ("stereographic_fisheye", "LENSMODEL_STEREOGRAPHIC", [620.0, 620.0, 961.5, 598.5], 1920,
     1200),
    ("stereographic_f50", "LENSMODEL_STEREOGRAPHIC", [50.0, 50.2, 99.5, 79.5], 200, 160),
    ("stereographic_f20000", "LENSMODEL_STEREOGRAPHIC", [20000.0, 20000.0, 2047.5, 1499.5],
     4096, 3000),
    ("kb4_fisheye150", "LENSMODEL_KB4",
     [600.0, 600.5, 961.5, 598.5, 0.02, -0.005, 0.001, -0.0001], 1920, 1200),
    ("kb4_stereo_like", "LENSMODEL_KB4",
     [620.0, 620.0, 961.5, 598.5, 1.0 / 12, 1.0 / 120, 17.0 / 20160, 31.0 / 362880], 1920,
     1200),
    ("kb4_f50", "LENSMODEL_KB4", [50.0, 50.0, 99.5, 79.5, -0.01, 0.002, 0.0, 0.0], 200, 160),
]


def kb4_project(v, intr):
    fx, fy, cx, cy = intr[:4]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    D = np.array(intr[4:8], dtype=np.float64)
    pts = np.ascontiguousarray(v.reshape(-1, 1, 3), dtype=np.float64)
    q, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)
    return q.reshape(-1, 2)


def kb4_unproject(q, intr):
    fx, fy, cx, cy = intr[:4]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    D = np.array(intr[4:8], dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, KB4_UNDISTORT_EPS)
    ab = cv2.fisheye.undistortPoints(
        np.ascontiguousarray(q.reshape(-1, 1, 2), dtype=np.float64), K, D, criteria=crit
    ).reshape(-1, 2)
    v = np.column_stack([ab, np.ones(len(ab))])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def project(v, model, intr):
    if model == "LENSMODEL_KB4":
        return kb4_project(v, intr)
    return mrcal.project(np.ascontiguousarray(v), model, np.array(intr))


def unproject(q, model, intr):
    if model == "LENSMODEL_KB4":
        return kb4_unproject(q, intr)
    return mrcal.unproject(np.ascontiguousarray(q), model, np.array(intr), normalize=True)


def grid_pixels(w, h):
    us = np.linspace(0.0, w - 1.0, GRID[0])
    vs = np.linspace(0.0, h - 1.0, GRID[1])
    return np.array([[u, v] for v in vs for u in us])


def random_dirs(rng, theta_max, n, min_z):
    """Directions with θ uniform in solid angle up to theta_max; z ≥ min_z."""
    out = []
    while len(out) < n:
        c = rng.uniform(np.cos(theta_max), 1.0)
        phi = rng.uniform(0.0, 2.0 * np.pi)
        s = np.sqrt(max(0.0, 1.0 - c * c))
        d = np.array([s * np.cos(phi), s * np.sin(phi), c])
        if d[2] >= min_z:
            out.append(d)
    return np.array(out)


def check_monotone(model, intr, points):
    """The Rust lenses reject fold-over regions: every vector must lie in the monotone part."""
    if model.startswith("LENSMODEL_OPENCV"):
        k = np.zeros(12)
        k[: len(intr) - 4] = intr[4:]
        k1, k2, _, _, k3, k4, k5, k6 = k[:8]
        a = points[:, 0] / points[:, 2]
        b = points[:, 1] / points[:, 2]
        rmax = np.sqrt(a * a + b * b).max()
        r = np.linspace(0.0, rmax, 20001)
        t = r * r
        h = r * (1 + k1 * t + k2 * t**2 + k3 * t**3) / (1 + k4 * t + k5 * t**2 + k6 * t**3)
        den = 1 + k4 * t + k5 * t**2 + k6 * t**3
        assert (np.diff(h) > 0).all() and (den > 0).all(), f"{model} {intr}: fold inside image"
    elif model == "LENSMODEL_KB4":
        k1, k2, k3, k4 = intr[4:8]
        th = np.arctan2(np.hypot(points[:, 0], points[:, 1]), points[:, 2]).max()
        th = np.linspace(0.0, th, 20001)
        t = th * th
        d = 1 + 3 * k1 * t + 5 * k2 * t**2 + 7 * k3 * t**3 + 9 * k4 * t**4
        assert (d > 0).all(), f"{model} {intr}: fold inside image"


def make_case(rng, name, model, intr, w, h):
    grid_q = grid_pixels(w, h)
    if model == "LENSMODEL_KB4":
        # OpenCV's fisheye divides by z: keep pixels whose ray is below KB4_MAX_THETA.
        k = np.array(intr[4:8])
        th = KB4_MAX_THETA
        thd_max = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
        thd = np.hypot((grid_q[:, 0] - intr[2]) / intr[0], (grid_q[:, 1] - intr[3]) / intr[1])
        # cv2.fisheye.undistortPoints also clamps θ_d to π/2.
        grid_q = grid_q[thd < min(thd_max, 0.99 * np.pi / 2)]
    grid_rays = unproject(grid_q, model, intr)
    if model == "LENSMODEL_KB4":
        # Drop OpenCV's non-converged sentinel (-1e6, -1e6), which lands near θ = 90°.
        keep = np.isfinite(grid_rays).all(axis=1) & (grid_rays[:, 2] > np.cos(KB4_MAX_THETA))
        grid_q, grid_rays = grid_q[keep], grid_rays[keep]
    assert np.isfinite(grid_rays).all(), name
    depths = np.exp(rng.uniform(np.log(0.2), np.log(50.0), len(grid_rays)))
    pts = [grid_rays * depths[:, None]]
    theta_corner = np.arccos(np.clip(grid_rays[:, 2], -1.0, 1.0)).max()
    min_z = 1e-3 if model == "LENSMODEL_KB4" else (
        -1.0 if model == "LENSMODEL_STEREOGRAPHIC" else 1e-3)
    dirs = random_dirs(rng, 0.98 * theta_corner, N_RANDOM, min_z)
    depths = np.exp(rng.uniform(np.log(0.2), np.log(50.0), N_RANDOM))
    pts.append(dirs * depths[:, None])
    pts.append(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 7.5], [1e-9, -2e-9, 1.0],
                         [3e-6, 1e-6, 2.0], [-1e-3, 2e-3, 0.5]]))
    pts = np.concatenate(pts)
    check_monotone(model, intr, pts)
    q = project(pts, model, intr)
    assert np.isfinite(q).all(), name
    return {
        "name": name,
        "lensmodel": model,
        "intrinsics": [float(x) for x in intr],
        "image_width": w,
        "image_height": h,
        "reference": "cv2.fisheye" if model == "LENSMODEL_KB4" else "mrcal",
        "points": pts.tolist(),
        "pixels": q.tolist(),
        "unproject_pixels": grid_q.tolist(),
        "unproject_rays": grid_rays.tolist(),
        "corner_theta_deg": float(np.degrees(theta_corner)),
    }


def main():
    rng = np.random.default_rng(SEED)
    out = {
        "format": "parallax-lens-vectors",
        "format_version": 1,
        "generator": "tools/lens_vectors.py",
        "mrcal_version": getattr(mrcal, "__version__", "unknown"),
        "opencv_version": cv2.__version__,
        "cases": [make_case(rng, *c) for c in CASES],
    }
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(root, "calib", "tests", "data", "lens_vectors.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    for c in out["cases"]:
        print(f"{c['name']:24s} {len(c['points']):4d} points, corner θ = "
              f"{c['corner_theta_deg']:.1f}°", file=sys.stderr)
    print(path, file=sys.stderr)


if __name__ == "__main__":
    main()
