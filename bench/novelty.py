"""Novelty filter throughput (issue 4): ours vs KISS-ICP's VoxelHashMap and scipy's cKDTree.

The map: ground returns on a lattice of spacing δ_ob (every point kept: the densest map Algorithm 1
allows on a surface), 10^5, 10^6 and 10^7 points, built once per size by bulk insertion. The stream:
scans of a 16-ring LiDAR (elevations −60°…−15°, 0.2° azimuth steps, points in scan order: ring by
ring, azimuth by azimuth) from a drone 20 m up flying across the map, ranges with 2 cm noise.
Each method processes the same scans against the same starting map:

* ours: ``NoveltyMap.insert`` (exact Algorithm 1, incremental voxel hash, numba);
* KISS-ICP 1.x ``VoxelHashMap.add_points`` with voxel size δ_ob·√max_points_per_voxel, so that its
  minimum spacing (voxel_size / √max_points_per_voxel) equals δ_ob — an approximation of Algorithm 1
  (it compares a point only with points of its own voxel); its numpy → Vector3dVector conversion is
  part of its Python API and counted;
* scipy ``cKDTree`` rebuilt per scan (the paper's k-d tree): exact Algorithm 1, the map query
  vectorised, the within-scan part resolved greedily over the candidates (at 10^6 only).

    .venv/bin/python bench/novelty.py [--quick]

Times are the best of ``--reps`` runs (wall clock; CPU time too, as ``cpu_*``, since the machine
may be shared). The last line of stdout is one JSON object of figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from aerotwin.core.novelty import NoveltyMap  # noqa: E402

DELTA = 0.1
C_RANGE = 60.0
ALT = 20.0
KISS_MAX_POINTS = 20


def lattice(n: int) -> np.ndarray:
    side = int(np.ceil(np.sqrt(n)))
    i = np.arange(n)
    g = np.column_stack([(i % side) * DELTA, (i // side) * DELTA, np.zeros(n)]).astype(np.float32)
    return g - np.array([side * DELTA / 2, side * DELTA / 2, 0], np.float32)  # centred on the origin


def scans(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    el = np.deg2rad(np.linspace(-60, -15, 16))
    az = np.deg2rad(np.arange(0, 360, 0.2))
    out = []
    for k in range(count):
        x = np.array([-20.0 + 40.0 * k / max(count - 1, 1), 3.0 * np.sin(k / 3), ALT])
        ee, aa = np.meshgrid(el, az, indexing="ij")  # ring by ring: scan order
        d = np.column_stack([(np.cos(ee) * np.cos(aa)).ravel(), (np.cos(ee) * np.sin(aa)).ravel(), np.sin(ee).ravel()])
        r = ALT / -d[:, 2] + rng.normal(0, 0.02, len(d))
        out.append(((x + d * r[:, None]).astype(np.float32), x))
    return out


def kdtree_algorithm1(map_pts: np.ndarray, stream) -> tuple[float, list[np.ndarray]]:
    """Exact Algorithm 1 with a cKDTree rebuilt for every scan (the paper's approach)."""
    cur = map_pts.astype(np.float64)
    masks = []
    t0 = time.perf_counter()
    for pts, x in stream:
        p = pts.astype(np.float64)
        tree = cKDTree(cur)  # rebuilt per scan
        e = p - x
        in_range = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2]) <= C_RANGE
        d, _ = tree.query(p, k=1, distance_upper_bound=DELTA * 1.0000001)
        cand = np.flatnonzero(in_range & (d >= DELTA))
        keep = np.zeros(len(p), bool)
        if len(cand):
            sub = p[cand]
            pairs = cKDTree(sub).query_pairs(DELTA, output_type="ndarray")
            if len(pairs):
                dd = np.linalg.norm(sub[pairs[:, 0]] - sub[pairs[:, 1]], axis=1)
                pairs = pairs[dd < DELTA]
            conflicts: dict[int, list[int]] = {}
            for a, b in pairs:  # a < b: b conflicts with the earlier a
                conflicts.setdefault(int(b), []).append(int(a))
            ok = np.ones(len(cand), bool)
            for b in sorted(conflicts):
                if any(ok[a] for a in conflicts[b]):
                    ok[b] = False
            keep[cand[ok]] = True
        masks.append(keep)
        cur = np.vstack([cur, p[keep]])
    return time.perf_counter() - t0, masks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer scans, no 10^7 map (a smoke run)")
    ap.add_argument("--scans", type=int, default=16, help="scans per stream (~28,800 rays each)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions per method and map; the best counts")
    a = ap.parse_args(argv)
    from kiss_icp.mapping import VoxelHashMap

    rng = np.random.default_rng(0)
    stream = scans(rng, 4 if a.quick else a.scans)
    n_stream = sum(len(p) for p, _ in stream)
    sizes = [10**5, 10**6] if a.quick else [10**5, 10**6, 10**7]
    warm = NoveltyMap(DELTA, C_RANGE)  # compile (cached) outside the timings
    warm.insert(stream[0][0][:1000], stream[0][1])
    figures: dict[str, float | int | bool] = {"delta_ob": DELTA, "c_range": C_RANGE, "stream_points": n_stream,
                                              "scans": len(stream)}
    print(f"stream: {len(stream)} scans, {n_stream} points in scan order; δ_ob = {DELTA} m, C_range = {C_RANGE} m")
    for n in sizes:
        tag = f"1e{int(round(np.log10(n)))}"
        base = lattice(n)
        built = NoveltyMap(DELTA, C_RANGE)
        t0 = time.perf_counter()
        built.add(base)
        build = time.perf_counter() - t0
        t_ours = t_kiss = c_ours = c_kiss = float("inf")
        for _ in range(a.reps):  # best of a.reps, each from the same starting map (the machine is shared)
            ours = built.copy()
            t0, c0 = time.perf_counter(), time.process_time()
            our_masks = [ours.insert(p, x) for p, x in stream]
            t_ours, c_ours = min(t_ours, time.perf_counter() - t0), min(c_ours, time.process_time() - c0)
            kiss = VoxelHashMap(DELTA * np.sqrt(KISS_MAX_POINTS), C_RANGE, KISS_MAX_POINTS)
            kiss.add_points(base.astype(np.float64))
            t0, c0 = time.perf_counter(), time.process_time()
            for p, _ in stream:
                kiss.add_points(p.astype(np.float64))
            t_kiss, c_kiss = min(t_kiss, time.perf_counter() - t0), min(c_kiss, time.process_time() - c0)
            del kiss
        accepted = int(sum(m.sum() for m in our_masks))
        figures[f"points_per_s_{tag}"] = round(n_stream / t_ours)
        figures[f"kiss_icp_points_per_s_{tag}"] = round(n_stream / t_kiss)
        figures[f"speedup_vs_kiss_icp_{tag}"] = round(t_kiss / t_ours, 2)
        figures[f"cpu_points_per_s_{tag}"] = round(n_stream / c_ours)  # CPU time: less sensitive to a busy machine
        figures[f"cpu_speedup_vs_kiss_icp_{tag}"] = round(c_kiss / c_ours, 2)
        figures[f"accepted_{tag}"] = accepted
        figures[f"bytes_per_point_{tag}"] = round(ours.nbytes / len(ours), 1)
        print(f"map {n:>10,d}: ours {n_stream / t_ours / 1e6:6.2f} M points/s ({accepted} new), KISS-ICP add_points "
              f"{n_stream / t_kiss / 1e6:6.2f} M points/s → ×{t_kiss / t_ours:.2f}; bulk build {build:.1f} s; "
              f"{ours.nbytes / len(ours):.1f} bytes/point")
        if n == 10**6:
            kd_stream = stream[: min(len(stream), 6)]
            t_kd, kd_masks = kdtree_algorithm1(base, kd_stream)
            n_kd = sum(len(p) for p, _ in kd_stream)
            fresh = NoveltyMap(DELTA, C_RANGE)
            fresh.add(base)
            t0 = time.perf_counter()
            same_masks = [fresh.insert(p, x) for p, x in kd_stream]
            t_same = time.perf_counter() - t0
            identical = all(np.array_equal(u, v) for u, v in zip(same_masks, kd_masks))
            figures["ckdtree_points_per_s_1e6"] = round(n_kd / t_kd)
            figures["speedup_vs_ckdtree_1e6"] = round((t_kd / n_kd) / (t_same / n_kd), 1)
            figures["identical_to_ckdtree_algorithm1"] = identical
            print(f"map {n:>9,d}: cKDTree rebuilt per scan {n_kd / t_kd / 1e6:6.3f} M points/s over {len(kd_stream)} "
                  f"scans → ours ×{t_kd / t_same:.1f}; same accepted points: {identical}")
        del ours, built, base
    figures["bytes_per_point"] = figures[f"bytes_per_point_{'1e7' if not a.quick else '1e6'}"]
    try:
        import os

        figures["load_average_1min"] = round(os.getloadavg()[0], 2)
        figures["cpus"] = os.cpu_count()
    except OSError:
        pass
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
