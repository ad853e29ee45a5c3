#!/usr/bin/python3
"""Reference projections and gradients of mrcal's splined stereographic lens model.

Writes calib/tests/data/splined_vectors.json, read by calib/tests/splined_vectors.rs. The
Rust test needs no mrcal; rerun this script only to change the vectors.

  apt-get install -y mrcal python3-mrcal
  /usr/bin/python3 tools/splined_vectors.py

Each case is a model string, seeded random intrinsics (a plausible core and control values
of a realistic size), and camera-frame points:
  * seeded random directions over the knot domain and a little past it (mrcal clamps to the
    edge patch there, which the vectors then test);
  * points exactly on knot lines (patch boundaries, where the clamping/rounding matters);
  * the optical axis, points just off it, points behind the image plane (theta > 90 deg).
For every point: mrcal.project(..., get_gradients=True) gives q, dq/dp and dq/dintrinsics,
stored sparse as [index, dqx/di, dqy/di] for every column mrcal left non-zero (the test
checks that ours is zero everywhere else). Unprojection pairs come from mrcal.unproject of pixels inside the
knot domain. A last entry holds mrcal's regularisation terms of a small problem
(mrcal.optimizer_callback), for the solver's copy of them.
"""

import json
import os
import sys

import numpy as np

import mrcal

SEED = 20261221
N_RANDOM = 20
# Knot lines sampled per axis (patch boundaries).
N_KNOT_LINES = 6
# Control values: mrcal's regularisation keeps them ~0.2 in u units at the most; real lenses
# near the centre are much smaller. Random values up to this scale test every weight.
CTRL_SCALE = 0.05

CASES = [
    # (name, model, core fx fy cx cy)
    ("cubic_4x4_fov90",
     "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=4_Ny=4_fov_x_deg=90",
     [420.0, 415.0, 330.0, 250.0]),
    ("cubic_6x5_fov150",
     "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=6_Ny=5_fov_x_deg=150",
     [300.0, 302.0, 640.5, 480.25]),
    ("cubic_16x12_fov120",
     "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120",
     [550.0, 548.0, 959.5, 599.5]),
    ("quadratic_5x4_fov150",
     "LENSMODEL_SPLINED_STEREOGRAPHIC_order=2_Nx=5_Ny=4_fov_x_deg=150",
     [310.0, 309.0, 400.0, 300.0]),
    ("quadratic_10x8_fov200",
     "LENSMODEL_SPLINED_STEREOGRAPHIC_order=2_Nx=10_Ny=8_fov_x_deg=200",
     [250.0, 251.0, 700.0, 520.0]),
]


def directions_from_u(u):
    """Unit rays whose stereographic image is u (N x 2)."""
    s2 = 0.25 * np.sum(u * u, axis=-1)
    v = np.column_stack((u[:, 0], u[:, 1], 1.0 - s2)) / (1.0 + s2)[:, None]
    return v / np.linalg.norm(v, axis=-1)[:, None]


def sparse(g):
    """The non-zero columns of one point's 2 x N intrinsics gradient: [[index, dqx, dqy]]."""
    cols = np.nonzero(np.any(g != 0.0, axis=0))[0]
    return [[int(i), float(g[0, i]), float(g[1, i])] for i in cols]


def case(rng, name, model, core):
    meta = mrcal.lensmodel_metadata_and_config(model)
    n = mrcal.lensmodel_num_params(model)
    ux, uy = mrcal.knots_for_splined_models(model)
    intrinsics = np.array(core + list(rng.uniform(-CTRL_SCALE, CTRL_SCALE, n - 4)))

    hx, hy = ux[-1], uy[-1]
    # Random u over 1.15x the knot span: the outer part exercises the clamped patches.
    u_rand = np.column_stack((rng.uniform(-1.15 * hx, 1.15 * hx, N_RANDOM),
                              rng.uniform(-1.15 * hy, 1.15 * hy, N_RANDOM)))
    # On knot lines: each knot x with random y, and each knot y with random x.
    kx = rng.choice(ux, min(N_KNOT_LINES, len(ux)), replace=False)
    ky = rng.choice(uy, min(N_KNOT_LINES, len(uy)), replace=False)
    u_knots = np.vstack((np.column_stack((kx, rng.uniform(-hy, hy, len(kx)))),
                         np.column_stack((rng.uniform(-hx, hx, len(ky)), ky))))
    u_all = np.vstack((u_rand, u_knots, [[0.0, 0.0], [1e-7, -2e-7]]))
    v = directions_from_u(u_all)
    # Varied ranges; camera-frame points, not just unit rays.
    ranges = rng.uniform(0.3, 30.0, len(v))
    points = v * ranges[:, None]
    # Off-axis and behind-the-image-plane points (theta 100 deg, 120 deg), away from the
    # backward axis where |p| + z cancels.
    extra = []
    for th_deg, az_deg in ((100.0, 30.0), (120.0, -140.0), (95.0, 200.0)):
        th, az = np.radians(th_deg), np.radians(az_deg)
        extra.append([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)])
    points = np.vstack((points, 2.5 * np.array(extra)))

    q, dq_dp, dq_di = mrcal.project(points, model, intrinsics, get_gradients=True)

    # Unprojection: pixels of points well inside the knot domain.
    inner = np.column_stack((rng.uniform(-0.8 * hx, 0.8 * hx, 20),
                             rng.uniform(-0.8 * hy, 0.8 * hy, 20)))
    qi = mrcal.project(directions_from_u(inner), model, intrinsics)
    rays = mrcal.unproject(qi, model, intrinsics, normalize=True)

    return {
        "name": name,
        "lensmodel": model,
        "config": {k: int(meta[k]) for k in ("order", "Nx", "Ny", "fov_x_deg")},
        "knots_x": ux.tolist(),
        "knots_y": uy.tolist(),
        "intrinsics": intrinsics.tolist(),
        "points": points.tolist(),
        "pixels": q.tolist(),
        "dq_dp": dq_dp.tolist(),
        "dq_dintrinsics": [sparse(g) for g in dq_di],
        "unproject_pixels": qi.tolist(),
        "unproject_rays": rays.tolist(),
    }


def regularization_case(rng):
    """mrcal's regularisation terms of a small splined problem (one camera, core locked as
    mrcal's recipe does, 3 board views): mrcal.optimizer_callback's measurement vector from
    measurement_index_regularization on, with the number of board measurements they are
    scaled against."""
    model = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=6_Ny=5_fov_x_deg=150"
    n = mrcal.lensmodel_num_params(model)
    intrinsics = np.array([[300.0, 302.0, 320.0, 240.0] + list(rng.uniform(-0.05, 0.05, n - 4))])
    w, h = 10, 8
    frames = np.array([[0.1, 0.2, 0.0, -0.2, -0.1, 1.0],
                       [0.0, -0.2, 0.1, 0.1, 0.0, 1.2],
                       [0.2, 0.0, 0.0, 0.0, 0.1, 0.9]])
    obj = mrcal.ref_calibration_object(w, h, 0.05)
    obs = np.zeros((len(frames), h, w, 3))
    for i, rt in enumerate(frames):
        q = mrcal.project(mrcal.transform_point_rt(rt, obj), model, intrinsics[0])
        obs[i, :, :, :2] = q + rng.normal(0.0, 0.3, q.shape)
        obs[i, :, :, 2] = 1.0
    inputs = dict(
        intrinsics=intrinsics, extrinsics_rt_fromref=np.zeros((0, 6)), frames_rt_toref=frames,
        points=None, observations_board=obs,
        indices_frame_camintrinsics_camextrinsics=np.array(
            [[i, 0, -1] for i in range(len(frames))], dtype=np.int32),
        observations_point=None, indices_point_camintrinsics_camextrinsics=None,
        lensmodel=model, imagersizes=np.array([[640, 480]], dtype=np.int32),
        calibration_object_spacing=0.05, calobject_warp=None,
        do_optimize_intrinsics_core=False, do_optimize_intrinsics_distortions=True,
        do_optimize_extrinsics=False, do_optimize_frames=True, do_optimize_calobject_warp=False,
        do_apply_regularization=True, do_apply_outlier_rejection=False)
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)[1]
    i0 = mrcal.measurement_index_regularization(**inputs)
    nreg = mrcal.num_measurements_regularization(**inputs)
    return {
        "lensmodel": model,
        "intrinsics": intrinsics[0].tolist(),
        "board_measurements": int(i0),
        "regularization": x[i0:i0 + nreg].tolist(),
    }


def main():
    rng = np.random.default_rng(SEED)
    out = {
        "format": "parallax-splined-vectors",
        "generator": "tools/splined_vectors.py",
        "mrcal_version": getattr(mrcal, "__version__", "unknown"),
        "cases": [case(rng, *c) for c in CASES],
        "regularization": regularization_case(np.random.default_rng(SEED + 1)),
    }
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(here, "..", "calib", "tests", "data", "splined_vectors.json")
    with open(path, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {os.path.normpath(path)}: {len(out['cases'])} cases", file=sys.stderr)


if __name__ == "__main__":
    main()
