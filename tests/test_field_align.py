"""Scan-to-map alignment: recovers a known pose error on a synthetic room, and improves the map's
sharpness on the real Intel log (the Must-show 'alignment improving sharpness on real data')."""

from __future__ import annotations


import numpy as np

from conftest import need_data

import support.bench_align  # noqa: F401,E402  (bench/_align.py as _align, bench/ kept off sys.path)

from _align import (AlignParams, align_track, overlap_agreement, pose_matrix, sharpness,  # noqa: E402
                                  surface_distances)
from aerotwin.field.importers import Track


def _room_scan(pose_xy_yaw, n=360, rng=None):
    """A 2D scan of a 10 × 6 m room with a pillar, from a pose: oracle geometry by ray casting."""
    x0, y0, yaw = pose_xy_yaw
    ang = np.linspace(-np.pi, np.pi, n, endpoint=False)
    pts = []
    for a in ang:
        dx, dy = np.cos(a + yaw), np.sin(a + yaw)
        ts = []
        for wall, d in ((5.0, dx), (-5.0, dx)):
            if abs(d) > 1e-9 and (wall - x0) / d > 0:
                ts.append((wall - x0) / d)
        for wall, d in ((3.0, dy), (-3.0, dy)):
            if abs(d) > 1e-9 and (wall - y0) / d > 0:
                ts.append((wall - y0) / d)
        # a 1 m square pillar [1.5, 2.5] × [0.5, 1.5] breaks the symmetry (slab intersection)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = sorted(((1.5 - x0) / dx, (2.5 - x0) / dx))
            ty = sorted(((0.5 - y0) / dy, (1.5 - y0) / dy))
        t_in, t_out = max(tx[0], ty[0]), min(tx[1], ty[1])
        if np.isfinite(t_in) and t_in <= t_out and t_in > 0:
            ts.append(t_in)
        t = min(ts)
        pts.append((t * np.cos(a), t * np.sin(a), 0.0))
    p = np.asarray(pts)
    if rng is not None:
        p[:, :2] += rng.normal(0, 0.005, (len(p), 2))
    return p.astype(np.float32)


def test_alignment_recovers_a_drifting_pose():
    rng = np.random.default_rng(3)
    true = [(-2.0 + 0.1 * k, -0.5 + 0.05 * k, 0.02 * k) for k in range(15)]
    scans = [(float(k), _room_scan(p, rng=rng)) for k, p in enumerate(true)]
    # recorded poses drift: 2 cm and 0.3° more error per scan (odometry-like)
    rec = np.array([(x + 0.02 * k, y - 0.015 * k, yaw + np.radians(0.3) * k) for k, (x, y, yaw) in enumerate(true)])
    t = np.arange(15, dtype=float)
    tr = Track((0.0, 0.0, 0.0), t, np.c_[rec[:, :2], np.zeros(15)], np.c_[np.zeros((15, 2)), rec[:, 2]],
               np.zeros((15, 3)), np.ones(15, int), scans)
    out, rep = align_track(tr, AlignParams(local_scans=20))
    # the corrected poses agree with the truth relative to the first scan (ICP fixes the frame at scan 0)
    T0_true, T0_out = pose_matrix([*true[0][:2], 0], [0, 0, true[0][2]]), pose_matrix(out.position[0], out.attitude[0])
    for k in range(15):
        rel_true = np.linalg.inv(T0_true) @ pose_matrix([*true[k][:2], 0], [0, 0, true[k][2]])
        rel_out = np.linalg.inv(T0_out) @ pose_matrix(out.position[k], out.attitude[k])
        assert np.linalg.norm(rel_true[:3, 3] - rel_out[:3, 3]) < 0.02
    assert rep["sharpness_after"] < 0.5 * rep["sharpness_before"]


def test_alignment_sharpens_the_intel_map():
    from aerotwin.field.importers import read_clf

    tr = read_clf(need_data("b_2d_laser_scans", "intel.clf.bz2"), first=0, count=400)
    _, rep = align_track(tr)
    assert rep["sharpness_after"] < 0.8 * rep["sharpness_before"], rep
    assert rep["after"]["new_ground_fraction"] < 0.05


def test_sharpness_and_surface_distance_oracles():
    # a scan of a line, and the same line 3 cm off: sharpness is 3 cm; surface distance is 3 cm
    xs = np.linspace(0, 5, 200)
    line = np.c_[xs, np.zeros(200), np.zeros(200)]
    off = line + [0.0, 0.03, 0.0]
    s = sharpness([line, off], cap=1.0, voxel=0.001)
    assert abs(s["mean_m"] - 0.03) < 1e-6
    d = surface_distances(line[::4], off[2:-2])
    np.testing.assert_allclose(d, 0.03, atol=1e-6)
    agree = overlap_agreement(line[::4], off[2:-2] + [10, 0, 0])  # no overlap at all
    assert agree["overlap_points"] == 0
