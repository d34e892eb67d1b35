"""3D Tiles export cost as the map grows, and the layout it makes (issue 31 item 3).

    python bench/tiles3d_export.py [--sizes 250000,1000000,2000000] [--out DIR]

For every airborne file of the shared data (AEROTWIN_DATA, default ../shared/data) and for synthetic city maps
of the given sizes (a ground of uneven density, building walls and roofs over a square that grows with the
map, ~25 points per m² on the ground), the writer ``aerotwin export --format 3dtiles`` uses
(``aerotwin.formats.tiles3d.write_tileset`` with the defaults) is timed (wall and this process's CPU time: on a
shared machine the CPU time is the figure that holds), with its tiles, bytes per point and
the points per leaf. Peers in the same run, on the same points: the map written as one LAZ file
(``aerotwin export OUT.laz``'s writer, ``write_las``), and the tile count of the fixed 20 m grid the
adaptive tree replaced (the number of occupied 20 m cells: one tile each). Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def city(n: int, seed: int = 0) -> np.ndarray:
    """n points of a synthetic district: 60% ground (denser near the middle), 40% on box buildings."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(0.6 * n / 25.0)  # ~25 returns per m² of ground on average
    g = int(0.6 * n)
    ground = rng.random((g, 2)) * side
    near = rng.random(g) < 0.5  # half the ground returns in the middle third: uneven density
    ground[near] = side / 3 + rng.random((int(near.sum()), 2)) * side / 3
    ground = np.c_[ground, 0.05 * rng.standard_normal(g)]
    b = n - g
    k = max(1, int(side / 40) ** 2)  # one building per 40 × 40 m block
    centres = rng.random((k, 2)) * side
    size = 8 + rng.random((k, 3)) * [20, 20, 30]
    which = rng.integers(0, k, b)
    u = rng.random((b, 3))
    face = rng.integers(0, 5, b)  # four walls and the roof
    lo = centres[which] - size[which, :2] / 2
    x = lo[:, 0] + u[:, 0] * size[which, 0]
    y = lo[:, 1] + u[:, 1] * size[which, 1]
    z = u[:, 2] * size[which, 2]
    x = np.where(face == 0, lo[:, 0], np.where(face == 1, lo[:, 0] + size[which, 0], x))
    y = np.where(face == 2, lo[:, 1], np.where(face == 3, lo[:, 1] + size[which, 1], y))
    z = np.where(face == 4, size[which, 2], z)
    return np.r_[ground, np.c_[x, y, z]]


def measure(name: str, pts: np.ndarray, geo, offset, root: Path) -> dict:
    from aerotwin.formats.tiles3d import map_tiles, write_tileset
    from aerotwin.processor.tools import write_las

    out = root / name
    t0, c0 = time.perf_counter(), time.process_time()
    ts = write_tileset(out, map_tiles(pts, []), geo_zero=geo, offset=offset)
    t1, c1 = time.perf_counter(), time.process_time()
    write_las(root / f"{name}.laz", pts, geo)
    t2, c2 = time.perf_counter(), time.process_time()
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    leaves = [v["extras"]["points"] for v in ts.point_tiles.values() if v["extras"]["lod"] == "all"]
    grid = len(np.unique(np.floor(pts[:, :2] / 20.0).astype(np.int64), axis=0))
    row = {"name": name, "points": len(pts), "tiles": len(ts.point_tiles), "leaf_min": min(leaves),
           "leaf_max": max(leaves), "export_s": round(t1 - t0, 3), "export_cpu_s": round(c1 - c0, 3),
           "cpu_us_per_point": round(1e6 * (c1 - c0) / len(pts), 2), "bytes_per_point": round(size / len(pts), 2),
           "laz_s": round(t2 - t1, 3), "laz_cpu_s": round(c2 - c1, 3),
           "laz_bytes_per_point": round((root / f"{name}.laz").stat().st_size / len(pts), 2),
           "fixed_grid_20m_tiles": grid}
    shutil.rmtree(out)
    print(json.dumps(row), file=sys.stderr)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="250000,1000000,2000000")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one)")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO / "tests"))
    root = Path(a.out or tempfile.mkdtemp(prefix="tiles3d_bench_"))
    rows = []
    data = Path(os.environ.get("AEROTWIN_DATA", REPO.parent / "shared" / "data")) / "d_airborne_lidar"
    from aerotwin.recon.fileio import SceneFrame, read_cloud, read_crs

    measure("warm-up", city(30_000, seed=1), (47.37, 8.54, 400.0), None, root)  # imports (scipy, pygltflib) untimed
    for src in sorted(p for p in data.rglob("*") if p.suffix.lower() in (".las", ".laz", ".pcd")):
        pts, _ = read_cloud(src)
        frame = SceneFrame.choose(pts, read_crs(src), enu=True)
        rows.append(measure(src.name, frame.to_scene(pts), frame.geo_zero, frame.offset, root))
    synth = []
    for n in (int(s) for s in a.sizes.split(",") if s):
        synth.append(measure(f"city_{n}", city(n), (47.37, 8.54, 400.0), None, root))
    rows += synth
    if a.out is None:
        shutil.rmtree(root, ignore_errors=True)
    load = os.getloadavg()[0]
    first, last = (synth[0], synth[-1]) if synth else ({}, {})
    print(json.dumps({"rows": rows, "load_avg_1min": round(load, 2),
                      "city_cpu_us_per_point_last_over_first":
                          round(last["cpu_us_per_point"] / first["cpu_us_per_point"], 2)
                      if synth else None,
                      "city_bytes_per_point_last_over_first":
                          round(last["bytes_per_point"] / first["bytes_per_point"], 3)
                      if synth else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
