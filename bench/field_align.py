"""Scan-to-map alignment on the real Intel Research Lab log: the map's sharpness (mean distance of
each new scan's points to the map before it) with the recorded poses (raw wheel odometry), with our
alignment (Open3D ICP against the local map, seeded by the recorded pose), and with the peer
KISS-ICP (LiDAR-only odometry, its own voxel map), measured in one run.

    .venv/bin/python bench/field_align.py [--scans 1000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from _align import align_track, place, sharpness  # noqa: E402
from aerotwin.core.frames import pose_matrix  # noqa: E402
from aerotwin.field.importers import read_clf  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "b_2d_laser_scans" / "intel.clf.bz2"


def kiss_icp_map(track):
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.mapping.voxel_size = 0.1
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = 40.0, 0.1, False
    odom = KissICP(cfg)
    world = []
    for _, p in track.scans:
        odom.register_frame(p.astype(np.float64), np.zeros(len(p)))
        world.append(place(p, odom.last_pose))
    return world


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=1000)
    ap.add_argument("--first", type=int, default=0)
    args = ap.parse_args()
    tr = read_clf(DATA, first=args.first, count=args.scans)
    raw = [place(p, pose_matrix(tr.position[np.searchsorted(tr.t, ts)], tr.attitude[np.searchsorted(tr.t, ts)]))
           for ts, p in tr.scans]
    s_raw = sharpness(raw)
    t0 = time.perf_counter()
    _, rep = align_track(tr)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    kiss = kiss_icp_map(tr)
    t_kiss = time.perf_counter() - t0
    s_kiss = sharpness(kiss)
    n = len(tr.scans)
    print(f"Intel log, scans {args.first}..{args.first + n - 1} ({tr.t[-1] - tr.t[0]:.0f} s of driving)")
    print(f"  sharpness, recorded odometry        : {s_raw['mean_m'] * 100:.2f} cm (median {s_raw['median_m'] * 100:.2f})")
    print(f"  sharpness, ours (Open3D ICP, local) : {rep['after']['mean_m'] * 100:.2f} cm (median "
          f"{rep['after']['median_m'] * 100:.2f}), {t_ours / n * 1e3:.1f} ms/scan")
    print(f"  sharpness, KISS-ICP (peer)          : {s_kiss['mean_m'] * 100:.2f} cm (median "
          f"{s_kiss['median_m'] * 100:.2f}), {t_kiss / n * 1e3:.1f} ms/scan")
    print(f"  correction at the end: {rep['final_correction_m']:.2f} m, {rep['final_correction_deg']:.1f}°")
    print(json.dumps({"scans": n, "sharpness_raw_m": s_raw["mean_m"], "sharpness_aligned_m": rep["after"]["mean_m"],
                      "sharpness_kiss_icp_m": s_kiss["mean_m"],
                      "aligned_over_raw": rep["after"]["mean_m"] / s_raw["mean_m"],
                      "aligned_over_kiss_icp": rep["after"]["mean_m"] / s_kiss["mean_m"],
                      "ms_per_scan_aligned": t_ours / n * 1e3, "ms_per_scan_kiss_icp": t_kiss / n * 1e3,
                      "time_ratio_aligned_over_kiss_icp": t_ours / t_kiss}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
