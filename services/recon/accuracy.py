"""Accuracy (the paper's Section 5 and Table 4, docs/design.md §4.11).

* Table 4: the mean distance of points to their plane of best fit over planar patches, before and after
  processing (outlier removal + WLOP), with the point counts.
* Against a ground-truth surface (the sim's city mesh, the Stanford bunny's ``bun_zipper.ply``): the
  Chamfer and Hausdorff distances of the raw points, the WLOP points and the mesh.

``aerotwin accuracy RAW [...]`` prints both; ``aerotwin accuracy --bunny DIR`` runs the bunny case;
``aerotwin accuracy --model ...`` hands over to the error-propagation model's table (``error_model_cli.py``, the model
in ``aerotwin.core.error_model``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BUNNY_SCANS = ("bun000.ply", "bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply")


# ---------------------------------------------------------------- Table 4

def plane_distances(points: np.ndarray) -> np.ndarray:
    """|distance| of each point to the least-squares plane through them (total least squares: the
    plane through the centroid normal to the smallest principal axis)."""
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    return np.abs((p - c) @ vt[2])


@dataclass
class Patch:
    """Points within ``slab`` of the plane n·p = d whose in-plane coordinates (along axes u, v) lie in
    [lo, hi]: a cropped planar region, the same crop for the raw and the processed cloud."""

    normal: np.ndarray
    d: float
    u: np.ndarray
    v: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    slab: float

    def select(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        uv = np.stack([p @ self.u, p @ self.v], axis=1)
        return ((np.abs(p @ self.normal - self.d) <= self.slab) & (uv >= self.lo).all(axis=1)
                & (uv <= self.hi).all(axis=1))


def box_patch(box: np.ndarray) -> Patch:
    """A horizontal patch from an axis-aligned box [xmin, ymin, zmin, xmax, ymax, zmax]."""
    b = np.asarray(box, dtype=np.float64)
    zc, half = 0.5 * (b[2] + b[5]), 0.5 * (b[5] - b[2])
    return Patch(np.array([0.0, 0.0, 1.0]), zc, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), b[[0, 1]], b[[3, 4]],
                 half)


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def auto_patches(points: np.ndarray, n_planes: int = 4, threshold: float = 0.3, slab: float = 1.0,
                 cell: float = 6.0, min_points: int = 40, purity: float = 0.8, seed: int = 0) -> list[Patch]:
    """Cropped planar patches found on the raw cloud, as in the paper's Figure 17.

    RANSAC (Open3D ``segment_plane``) finds the ``n_planes`` largest planes one after another (each
    one's inliers removed before the next). Each plane is cut into ``cell`` × ``cell`` m squares in
    its own coordinates; a square becomes a patch when it holds ``min_points`` points within ``slab``
    of the plane and at least ``purity`` of them are RANSAC inliers (nothing else, a wall's foot or a
    tree, shares the crop)."""
    import open3d as o3d

    o3d.utility.random.seed(int(seed))
    pts = np.asarray(points, dtype=np.float64)
    rest = np.arange(len(pts))
    out: list[Patch] = []
    for _ in range(int(n_planes)):
        if len(rest) < min_points:
            break
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[rest]))
        model, idx = pcd.segment_plane(distance_threshold=float(threshold), ransac_n=3, num_iterations=500)
        if len(idx) < min_points:
            break
        n = np.asarray(model[:3], dtype=np.float64)
        scale = np.linalg.norm(n)
        n, d = n / scale, -float(model[3]) / scale
        u, v = _basis(n)
        near = np.abs(pts @ n - d) <= slab
        inlier = np.abs(pts @ n - d) <= threshold
        uv = np.stack([pts @ u, pts @ v], axis=1)
        cells = np.floor(uv / cell).astype(np.int64)
        for c in np.unique(cells[rest[idx]], axis=0):
            inside = near & (cells == c).all(axis=1)
            k = int(inside.sum())
            if k >= min_points and inlier[inside].mean() >= purity:
                out.append(Patch(n, d, u, v, c * cell, (c + 1) * cell, float(slab)))
        keep = np.ones(len(rest), bool)
        keep[idx] = False
        rest = rest[keep]
    return out


def table4(raw: np.ndarray, processed: np.ndarray, patches: list[Patch]) -> dict:
    """Table 4 over the patches: per patch and pooled, mean plane distance and point count."""
    rows = []
    for k, patch in enumerate(patches):
        a, b = raw[patch.select(raw)], processed[patch.select(processed)]
        if len(a) < 3 or len(b) < 3:
            continue
        da, db = plane_distances(a), plane_distances(b)
        rows.append({"patch": k, "before": float(da.mean()), "after": float(db.mean()), "n_before": len(a),
                     "n_after": len(b), "_sa": float(da.sum()), "_sb": float(db.sum())})
    nb, na = sum(r["n_before"] for r in rows), sum(r["n_after"] for r in rows)
    before = sum(r.pop("_sa") for r in rows) / nb if nb else float("nan")
    after = sum(r.pop("_sb") for r in rows) / na if na else float("nan")
    return {"before": before, "after": after, "n_before": nb, "n_after": na,
            "drop_pct": 100.0 * (1.0 - after / before) if nb and na and before > 0 else float("nan"),
            "patches": rows}


# ---------------------------------------------------------------- against a reference surface

def point_to_surface(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned distance of each point to the triangle mesh (Open3D RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    q = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def surface_distances(reference: tuple[np.ndarray, np.ndarray], points: np.ndarray | None = None,
                      mesh: tuple[np.ndarray, np.ndarray] | None = None, n_samples: int = 100_000,
                      rng: np.random.Generator | None = None) -> dict:
    """Chamfer and Hausdorff distance between a point set (or a mesh) and the reference surface.

    a→ref: each point (or each of ``n_samples`` area-uniform samples of the mesh) to the reference
    surface; ref→a: each of ``n_samples`` samples of the reference to the nearest point (or to the mesh
    surface). Chamfer = ½ (mean a→ref + mean ref→a); Hausdorff = the larger of the two maxima."""
    from scipy.spatial import cKDTree

    from .poisson import Mesh, sample_surface

    rng = np.random.default_rng(0) if rng is None else rng
    rv, rt = reference
    ref_samples = sample_surface(Mesh(np.asarray(rv, float), np.asarray(rt, np.int64), np.zeros_like(rv)), n_samples,
                                 rng)
    if mesh is not None:
        mv, mt = mesh
        a = sample_surface(Mesh(np.asarray(mv, float), np.asarray(mt, np.int64), np.zeros_like(mv)), n_samples, rng)
        back = point_to_surface(ref_samples, mv, mt)
    else:
        a = np.asarray(points, dtype=np.float64)
        back = cKDTree(a).query(ref_samples)[0]
    fwd = point_to_surface(a, rv, rt)
    return {"to_ref_mean": float(fwd.mean()), "from_ref_mean": float(back.mean()),
            "chamfer": float(0.5 * (fwd.mean() + back.mean())), "hausdorff": float(max(fwd.max(), back.max())),
            "n": len(a)}


def crop_mesh(vertices: np.ndarray, triangles: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """The triangles whose centroid lies in the box [lo, hi]: a city's ground truth cut to the
    scanned region (its ground runs on far past what any scan reached)."""
    from .poisson import Mesh, compact

    c = vertices[triangles].mean(axis=1)
    keep = ((c >= lo) & (c <= hi)).all(axis=1)
    m = compact(Mesh(np.asarray(vertices, float), np.asarray(triangles, np.int64)[keep], np.zeros_like(vertices)))
    return m.vertices, m.triangles


# ---------------------------------------------------------------- the bunny

def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def load_bunny(folder: str | Path, scans: tuple[str, ...] = BUNNY_SCANS, scanner_distance: float = 1.0,
               every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The bunny's range scans in the reference frame, with their scanner origins.

    ``bun.conf``'s convention (PROVENANCE.md): p_ref = R(q)ᵀ · p_scan + t with q = (x, y, z, w). Each
    Cyberware scan looks down its own −z axis, so the scanner sits on its +z axis; it is placed
    ``scanner_distance`` m out (only the direction matters to Eq. 8)."""
    folder = Path(folder)
    import open3d as o3d

    poses = {}
    for line in (folder / "bun.conf").read_text().splitlines():
        p = line.split()
        if len(p) == 9 and p[0] == "bmesh":
            poses[p[1]] = (np.array(p[2:5], float), _quat_matrix(*map(float, p[5:9])))
    pts, org = [], []
    for name in scans:
        t, R = poses[name]
        s = np.asarray(o3d.io.read_point_cloud(str(folder / name)).points)[::every]
        pts.append(s @ R + t)
        org.append(np.broadcast_to(R.T @ np.array([0.0, 0.0, scanner_distance]) + t, s.shape))
    return np.concatenate(pts), np.concatenate(org)


# ---------------------------------------------------------------- CLI

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aerotwin accuracy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("raw", nargs="?", help="raw point cloud (PLY/PCD/LAS/LAZ with sensor origins)")
    p.add_argument("--processed", help="processed cloud to score; default: run outlier removal + WLOP on RAW")
    p.add_argument("--mesh", help="mesh to score against --reference; default: Poisson of the processed cloud")
    p.add_argument("--reference", help="ground-truth surface mesh (PLY/OBJ/GLB) for Chamfer/Hausdorff")
    p.add_argument("--bunny", metavar="DIR",
                   help="score the Stanford bunny: DIR holds bun.conf, bun*.ply, bun_zipper.ply")
    p.add_argument("--patch", action="append", default=[], metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="a horizontal planar patch as a box (repeatable); default: RANSAC patches")
    p.add_argument("--auto-patches", type=int, default=4, help="RANSAC planes to cut into patches")
    p.add_argument("--patch-size", type=float, default=6.0, help="edge of the square patches cut from each plane, m")
    p.add_argument("--plane-threshold", type=float, default=0.3, help="RANSAC inlier distance, m")
    p.add_argument("--slab", type=float, default=1.0, help="half-width of a patch across its plane, m")
    p.add_argument("--sensor-origin", help="one sensor origin x,y,z for every point")
    p.add_argument("--trajectory", help="'t x y z' file; origins interpolated at --time-column")
    p.add_argument("--origin-columns", default="origin_x,origin_y,origin_z")
    p.add_argument("--time-column", default="gps_time")
    p.add_argument("--wlop-fraction", type=float, default=0.25)
    p.add_argument("--wlop-radius", type=float, default=1.0, help="WLOP support h, m")
    p.add_argument("--poisson-depth", type=int, default=8)
    p.add_argument("--every", type=int, default=1, help="--bunny: use every k-th point of each scan (faster)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the figures to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--model" in argv:  # the error-propagation model's table and plot
        from .error_model_cli import main as model_main

        return model_main([a for a in argv if a != "--model"])
    a = _parser().parse_args(argv)
    from .fileio import read_cloud, read_mesh, sensor_origins
    from .tile_pipeline import DegenerateTile, PipelineParams, reconstruct

    rng = np.random.default_rng(a.seed)
    params = PipelineParams(wlop_fraction=a.wlop_fraction, wlop_radius=a.wlop_radius, poisson_depth=a.poisson_depth)
    reference = None
    if a.bunny:
        raw, origins = load_bunny(a.bunny, every=a.every)
        reference = read_mesh(Path(a.bunny) / "bun_zipper.ply")
        params = PipelineParams(wlop_fraction=0.5, wlop_radius=0.003, wlop_iterations=10, poisson_depth=8)
    elif a.raw:
        raw, cols = read_cloud(a.raw)
        origins = sensor_origins(raw, cols, a.sensor_origin, a.trajectory, a.origin_columns, a.time_column)
    else:
        _parser().error("give RAW, --bunny DIR or --model")
    if a.reference:
        reference = crop_mesh(*read_mesh(a.reference), raw.min(axis=0) - a.slab, raw.max(axis=0) + a.slab)
    built = None
    try:
        if a.processed:
            processed, _ = read_cloud(a.processed)
        else:
            built = reconstruct(raw, origins, params, rng)
            processed = built.points
    except DegenerateTile as e:
        print(f"cannot process {a.raw or a.bunny}: {e}", file=sys.stderr)
        return 1
    out: dict = {}
    if not a.bunny:
        patches = ([box_patch(np.array([float(v) for v in s.split(",")])) for s in a.patch] if a.patch
                   else auto_patches(raw, a.auto_patches, a.plane_threshold, a.slab, a.patch_size, seed=a.seed))
        t4 = table4(raw, processed, patches)
        out["table4"] = t4
        print("Table 4 (mean distance to the plane of best fit)")
        print(f"  {'':16s}{'before':>12s}{'after':>12s}")
        print(f"  {'average distance':16s}{t4['before']:12.4f}{t4['after']:12.4f}   ({t4['drop_pct']:.1f} % lower)")
        print(f"  {'point count':16s}{t4['n_before']:12d}{t4['n_after']:12d}")
    if reference is not None:
        mesh = read_mesh(a.mesh) if a.mesh else None
        if mesh is None and built is not None:
            mesh = (built.mesh.vertices, built.mesh.triangles)
        rows = {"raw": surface_distances(reference, points=raw, rng=rng),
                "wlop": surface_distances(reference, points=processed, rng=rng)}
        if mesh is not None:
            rows["mesh"] = surface_distances(reference, mesh=mesh, rng=rng)
        out["reference"] = rows
        print("Against the reference surface")
        print(f"  {'':8s}{'n':>10s}{'to ref':>12s}{'from ref':>12s}{'chamfer':>12s}{'hausdorff':>12s}   (means, m)")
        for k, r in rows.items():
            print(f"  {k:8s}{r['n']:10d}{r['to_ref_mean']:12.5g}{r['from_ref_mean']:12.5g}{r['chamfer']:12.5g}"
                  f"{r['hausdorff']:12.5g}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
