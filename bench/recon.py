"""Reconstructor benchmark, each figure against a named peer measured in the same run.

1. Normal orientation on a multi-viewpoint scan of the sim's city: Eq. 8 toward each point's own
   sensor origin vs Open3D's ``orient_normals_consistent_tangent_plane`` (Hoppe's MST propagation,
   the method the paper timed at 4 h) and vs one camera location (``orient_normals_towards_camera_location``
   at the mean sensor position): time and % agreeing with the ground-truth normals.
2. WLOP: ours (numba, CGAL's kernel; and the paper's kernel) vs CGAL's
   ``wlop_simplify_and_regularize_point_set`` on the same noisy city tile, same h, iterations and
   kept fraction: time and mean distance of the output to the ground-truth surface. Ours is CGAL's
   algorithm (wlop.py), so its error is compared from CGAL's own initial subset (then both end at the
   same points), and over 3 more independent draws each. CGAL's time includes its Python API's point
   conversion (``cgal_wlop_0_iterations_s`` shows that part); ours runs numba on every core.
3. Screened Poisson (Open3D, one thread) seconds per tile by octree depth, and the whole per-tile
   pipeline. Times are the best of a few runs (the machine is shared).

    .venv/bin/python bench/recon.py          # last line: one JSON object
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))  # test material: support.doubles, support.scenes

import numpy as np  # noqa: E402


def timed(fn, *a, repeat: int = 1, **kw):
    """(result, best wall time of ``repeat`` runs): the minimum, because the machine is shared and
    other people's load only ever adds time."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*a, **kw)
        best = min(best, time.perf_counter() - t)
    return out, best


def main() -> int:
    import numba
    import open3d as o3d

    from aerotwin.recon import normals as nrm
    from aerotwin.recon.accuracy import point_to_surface
    from aerotwin.recon.tile_pipeline import reconstruct
    from aerotwin.recon.poisson import screened_poisson
    from support.scenes import city_scan
    from aerotwin.recon.tile_grid import TileStore
    from aerotwin.recon.wlop import cgal_wlop, wlop

    fig: dict = {}

    # 1. orientation
    scan = city_scan(seed=0, n_viewpoints=8, noise="ideal", n_azimuth=900)
    n, t_est = timed(nrm.estimate_normals, scan.points, 20, repeat=5)
    ours, t_ours = timed(nrm.orient_toward_origins, n, scan.points, scan.origins, repeat=5)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points))

    def tangent_plane():
        pcd.normals = o3d.utility.Vector3dVector(n.copy())
        pcd.orient_normals_consistent_tangent_plane(20)
        return np.asarray(pcd.normals).copy()

    tp, t_tp = timed(tangent_plane, repeat=2)
    pcd.normals = o3d.utility.Vector3dVector(n.copy())
    pcd.orient_normals_towards_camera_location(scan.viewpoints.mean(axis=0))
    one = np.asarray(pcd.normals).copy()
    truth = scan.true_normals
    fig["orientation_points"] = len(scan.points)
    fig["orientation_correct_pct"] = 100 * nrm.orientation_agreement(ours, truth)
    fig["tangent_plane_correct_pct"] = 100 * max(nrm.orientation_agreement(tp, truth),
                                                 nrm.orientation_agreement(-tp, truth))  # its global sign is free
    fig["one_location_correct_pct"] = 100 * nrm.orientation_agreement(one, truth)
    fig["orientation_s"] = t_ours
    fig["tangent_plane_s"] = t_tp
    fig["normal_estimation_s"] = t_est
    fig["orientation_speedup_vs_tangent_plane"] = t_tp / max(t_ours, 1e-9)
    fig["orientation_speedup_vs_tangent_plane_incl_estimation"] = (t_est + t_tp) / (t_est + t_ours)
    print(f"orientation on {len(scan.points)} points of an 8-viewpoint city scan:")
    print(f"  sensor origins (Eq. 8): {fig['orientation_correct_pct']:.1f} % correct in {t_ours * 1e3:.2f} ms")
    print(f"  consistent tangent plane: {fig['tangent_plane_correct_pct']:.1f} % in {t_tp:.2f} s "
          f"→ {fig['orientation_speedup_vs_tangent_plane']:.0f}× slower")
    print(f"  one camera location: {fig['one_location_correct_pct']:.1f} %")

    # 2. WLOP against CGAL on a noisy tile
    noisy = city_scan(seed=2, n_viewpoints=12, noise="sbas", lidar="vlp16", n_azimuth=300, z_range=(10, 20),
                      city_size=60.0, max_range=40.0, tilt=np.pi / 2)
    h, it, frac = 2.0, 20, 0.25
    pts = noisy.points
    wlop(pts[:500], np.random.default_rng(0), frac, h, 2)  # compile the numba passes outside the timing
    x_ours, t_w = timed(lambda: wlop(pts, np.random.default_rng(0), frac, h, it), repeat=3)  # our own draw
    x_huang, t_wh = timed(wlop, pts, np.random.default_rng(0), frac, h, it, kernel="huang")
    x_cgal, t_c = timed(cgal_wlop, pts, frac, h, it, repeat=3)
    start, t_c0 = timed(cgal_wlop, pts, frac, h, 0, repeat=3)  # CGAL's initial subset (its shuffle repeats per call)
    x_same = wlop(pts, None, frac, h, it, init=start)  # ours from CGAL's draw: the same algorithm, so CGAL's output
    err = lambda x: float(point_to_surface(x, noisy.vertices, noisy.triangles).mean())  # noqa: E731
    d = {k: err(v) for k, v in (("raw", pts), ("ours", x_same), ("own_draw", x_ours), ("huang", x_huang),
                                ("cgal", x_cgal))}
    # independent draws: ours from rng(k), CGAL's from the input permuted by rng(k) (its shuffle is fixed)
    draws = [(err(wlop(pts, np.random.default_rng(k), frac, h, it)),
              err(cgal_wlop(pts[np.random.default_rng(k).permutation(len(pts))], frac, h, it))) for k in (1, 2, 3)]
    fig.update({"wlop_points_in": len(pts), "wlop_points_out": len(x_ours), "wlop_s": t_w,
                "wlop_huang_kernel_s": t_wh, "cgal_wlop_s": t_c, "cgal_wlop_0_iterations_s": t_c0,
                "wlop_time_ratio_vs_cgal": t_w / t_c, "wlop_numba_threads": numba.get_num_threads(),
                "raw_mean_dist_to_truth_m": d["raw"], "wlop_mean_dist_to_truth_m": d["ours"],
                "cgal_wlop_mean_dist_to_truth_m": d["cgal"], "wlop_error_ratio_vs_cgal": d["ours"] / d["cgal"],
                "wlop_max_deviation_from_cgal_m": float(np.abs(x_same - x_cgal).max()),
                "wlop_own_draw_mean_dist_to_truth_m": d["own_draw"],
                "wlop_3_draws_mean_dist_to_truth_m": float(np.mean([a for a, _ in draws])),
                "cgal_wlop_3_draws_mean_dist_to_truth_m": float(np.mean([b for _, b in draws])),
                "wlop_huang_kernel_mean_dist_to_truth_m": d["huang"]})
    print(f"WLOP on {len(pts)} points (sbas noise), h={h} m, {it} iterations, keep {frac:.0%}:")
    print(f"  ours (CGAL kernel): {t_w:.2f} s; from CGAL's initial subset {d['ours']:.4f} m to the truth, "
          f"{fig['wlop_max_deviation_from_cgal_m']:.1e} m from CGAL's output; own draw {d['own_draw']:.4f} m")
    print(f"  ours (paper kernel): {t_wh:.2f} s, {d['huang']:.3f} m")
    print(f"  CGAL: {t_c:.2f} s ({t_c0:.2f} s of it with 0 iterations), {d['cgal']:.4f} m   (raw {d['raw']:.3f} m)  "
          f"→ time ratio ours/CGAL {fig['wlop_time_ratio_vs_cgal']:.2f}")
    print(f"  3 more draws each: ours {fig['wlop_3_draws_mean_dist_to_truth_m']:.4f} m, "
          f"CGAL {fig['cgal_wlop_3_draws_mean_dist_to_truth_m']:.4f} m")

    # 3. Poisson per tile by depth, on the busiest tile (service defaults) of a dense ideal scan
    from aerotwin.recon.config import ReconConfig

    cfg = ReconConfig.from_args([], env={})
    dense = city_scan(seed=0, n_viewpoints=12, noise="ideal", n_azimuth=1800)
    store = TileStore(cfg.tile_size, cfg.tile_margin)
    store.add(dense.points, dense.origins)
    tile = store.due(1)[0]
    pts, org = store.gather(tile)
    params = cfg.pipeline_params()
    res, t_tile = timed(lambda: reconstruct(pts, org, params, np.random.default_rng(0), store.bounds(tile)), repeat=2)
    by_depth = {}
    for depth in (6, 7, 8, 9):
        _, t = timed(screened_poisson, res.points, res.normals, depth, 1.1, 0.0, 1, params.wlop_radius, pts, repeat=5)
        by_depth[depth] = t
    fig["poisson_tile_points"] = len(res.points)
    fig["poisson_s_by_depth"] = by_depth
    fig["poisson_s_per_tile"] = by_depth[8]
    fig["pipeline_s_per_tile"] = t_tile
    fig["pipeline_tile_points"] = len(pts)
    fig["tile_size_m"] = cfg.tile_size
    print(f"Poisson on tile {tile} ({len(res.points)} WLOP points of {len(pts)}): "
          + ", ".join(f"depth {k}: {v:.2f} s" for k, v in by_depth.items()))
    print(f"  whole pipeline (outliers, normals, WLOP, Poisson, crop): {t_tile:.2f} s")
    print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in fig.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
