"""Command-line tools of the processor: ``aerotwin clean`` and ``aerotwin export``.

    aerotwin clean IN OUT [--mean-k K --std-ratio S | --threshold OMEGA --neighbours W]
    aerotwin export --fleet F OUT.ply|OUT.las|OUT.laz [--store DIR | --connect ENDPOINT]
    aerotwin export --fleet F OUT_BAG --format rosbag2     (a ROS 2 bag: PointCloud2 on /F/map, in frame map)
    aerotwin export --fleet F OUT_DIR --format 3dtiles     (3D Tiles 1.1: recon's meshes + the points, level of detail)

``clean`` reads PCD, PLY, LAS and LAZ, removes outliers (docs/design.md §4.7) and writes the kept points
(with their other attributes) in the format of OUT's extension. ``export`` writes a fleet's map from
its store on disk, or from the running processor's ``map/cloud`` queryable; LAS/LAZ files are in
ECEF (EPSG:4978, WKT in the header) computed from the geographic zero, which is also kept in an
``aerotwin`` VLR (lat0, lon0, h0) so the local ENU frame can be restored.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ECEF_WKT = ('GEOCCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
            'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["metre",1,'
            'AUTHORITY["EPSG","9001"]],AXIS["Geocentric X",OTHER],AXIS["Geocentric Y",OTHER],'
            'AXIS["Geocentric Z",NORTH],AUTHORITY["EPSG","4978"]]')
CLOUD_EXTS = (".pcd", ".ply", ".las", ".laz")


def _ext(path: str | Path) -> str:
    return Path(path).suffix.lower()


# ---------------------------------------------------------------- clean
def read_xyz(path: str | Path) -> np.ndarray:
    """(N, 3) float64 coordinates of a PCD, PLY, LAS or LAZ file."""
    ext = _ext(path)
    if ext in (".las", ".laz"):
        import laspy

        las = laspy.read(str(path))
        return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    if ext in (".pcd", ".ply"):
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(path))
        return np.asarray(pc.points, np.float64)
    raise ValueError(f"{path}: unsupported format {ext!r} (use one of {', '.join(CLOUD_EXTS)})")


def write_subset(src: str | Path, dst: str | Path, keep: np.ndarray) -> None:
    """Write the kept points of ``src`` to ``dst`` with their attributes where both formats allow."""
    si, do = _ext(src), _ext(dst)
    if do not in CLOUD_EXTS:
        raise ValueError(f"{dst}: unsupported format {do!r} (use one of {', '.join(CLOUD_EXTS)})")
    if si in (".las", ".laz") and do in (".las", ".laz"):
        import laspy

        las = laspy.read(str(src))
        out = laspy.LasData(las.header)
        out.points = las.points[keep]
        out.write(str(dst))
        return
    if si in (".pcd", ".ply"):
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(src)).select_by_index(np.flatnonzero(keep).tolist())
        if do in (".pcd", ".ply"):
            if not o3d.io.write_point_cloud(str(dst), pc):
                raise OSError(f"could not write {dst}")
            return
        write_las(dst, np.asarray(pc.points), geo_zero=None)
        return
    pts = read_xyz(src)[keep]
    if do in (".las", ".laz"):
        write_las(dst, pts, geo_zero=None)
    else:
        write_ply(dst, pts)


def clean_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin clean", description="Remove outliers from a PCD/PLY/LAS/LAZ file "
                                "(docs/design.md §4.7): statistical (PCL/Open3D) by default, or a fixed Ω (the paper).")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--mean-k", type=int, default=50, help="neighbours of the statistical mode (PCL's tutorial value)")
    p.add_argument("--std-ratio", type=float, default=1.0, help="Ω = mean + S·std (PCL's tutorial value)")
    p.add_argument("--convention", choices=("pcl", "open3d"), default="pcl",
                   help="statistical mode: PCL (k neighbours besides the point) or Open3D (k including it)")
    p.add_argument("--threshold", type=float, default=None, help="fixed Ω, m: the paper's mode (overrides the above)")
    p.add_argument("--neighbours", type=int, default=8, help="ω of the fixed-Ω mode (8: a point's ring on a surface)")
    a = p.parse_args(argv)
    from aerotwin.core.outliers import statistical_outlier_mask, threshold_outlier_mask

    try:
        pts = read_xyz(a.input)
        if a.threshold is not None:
            keep = threshold_outlier_mask(pts, a.neighbours, a.threshold)
            how = f"fixed Ω = {a.threshold} over ω = {a.neighbours} neighbours"
        else:
            keep = statistical_outlier_mask(pts, a.mean_k, a.std_ratio, a.convention)
            how = f"mean_k = {a.mean_k}, std_ratio = {a.std_ratio} ({a.convention})"
        write_subset(a.input, a.output, keep)
    except (OSError, ValueError) as e:
        print(f"aerotwin clean: {e}", file=sys.stderr)
        return 1
    print(f"{a.input}: kept {int(keep.sum())} points, removed {int((~keep).sum())} of {len(keep)} ({how}) "
          f"-> {a.output}")
    return 0


# ---------------------------------------------------------------- export
def write_ply(path: str | Path, points: np.ndarray, origins: np.ndarray | None = None) -> None:
    """Binary little-endian PLY: x y z (float32), and the sensor origin as origin_x/y/z where given."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if origins is not None:
        fields += [("origin_x", "<f4"), ("origin_y", "<f4"), ("origin_z", "<f4")]
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts.T
    if origins is not None:
        o = np.asarray(origins, np.float32).reshape(-1, 3)
        rec["origin_x"], rec["origin_y"], rec["origin_z"] = o.T
    head = ["ply", "format binary_little_endian 1.0", "comment aerotwin map, local ENU metres",
            f"element vertex {len(pts)}"] + [f"property float {n}" for n, _ in fields] + ["end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode())
        f.write(rec.tobytes())


def write_las(path: str | Path, points_enu: np.ndarray, geo_zero: tuple | None) -> None:
    """LAS 1.4 (LAZ by extension). With a geographic zero: ECEF (EPSG:4978) coordinates, the WKT CRS
    and an ``aerotwin`` VLR with the zero; without one, the coordinates as given and no CRS."""
    import laspy

    pts = np.asarray(points_enu, np.float64).reshape(-1, 3)
    vlrs = []
    if geo_zero is not None:
        import pymap3d

        lat0, lon0, h0 = (float(v) for v in geo_zero)
        x, y, z = pymap3d.enu2ecef(pts[:, 0], pts[:, 1], pts[:, 2], lat0, lon0, h0)
        pts = np.column_stack([x, y, z])
        vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(ECEF_WKT))
        vlrs.append(laspy.VLR(user_id="aerotwin", record_id=1, description="geo zero lat0 lon0 h0 (WGS84)",
                              record_data=json.dumps({"lat0": lat0, "lon0": lon0, "h0": h0, "frame": "ECEF"}).encode()))
    header = laspy.LasHeader(point_format=6, version="1.4")
    small = len(pts) and float(np.ptp(pts, axis=0).max()) < 1000.0
    header.scales = np.full(3, 1e-4 if small else 1e-3)  # 0.1 mm for small objects, 1 mm for city maps
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    if geo_zero is not None:
        header.global_encoding.wkt = True
    for v in vlrs:
        header.vlrs.append(v)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(str(path))


def export_main(argv: list[str] | None = None) -> int:
    from aerotwin.common.config import ServiceConfig, option
    from aerotwin.formats.tiles3d import TilesetParams
    from dataclasses import dataclass

    @dataclass
    class ExportConfig(ServiceConfig):
        """aerotwin export: a fleet's map to PLY, LAS or LAZ (LAS in ECEF with the geographic zero)."""

        SERVICE = "export"
        fleet: str = option("default", "the fleet whose map to export")
        out: str = option("map.ply", "output file: .ply, .las or .laz; a folder with --format 3dtiles",
                          positional=True)
        store: str = option("var/store", "the processor's store directory; '' = ask the running processor")
        format: str = option("auto", "auto: by OUT's extension; 3dtiles: OUT_DIR gets tileset.json with recon's "
                                     "mesh tiles (asked on map/mesh/*) and the points no mesh covers; rosbag2: "
                                     "OUT_DIR is a ROS 2 bag (MCAP, CDR) of the map as sensor_msgs/PointCloud2 (a "
                                     "recording's poses and paths too: aerotwin convert IN.mcap OUT --rosbag2)",
                             choices=("auto", "3dtiles", "rosbag2"))
        mesh_timeout_s: float = option(10.0, "3dtiles: how long recon's map/mesh/* answer may take")
        tile_points: int = option(TilesetParams.leaf_max_points, "3dtiles: a point tile with more is split "
                                  "(a quadtree; the parent keeps a subsample)")
        tile_min_points: int = option(TilesetParams.leaf_min_points, "3dtiles: no point tile with fewer (they "
                                      "stay in the parent): recon's minimum points per tile")
        lod_points: int = option(TilesetParams.lod_points, "3dtiles: points a parent tile keeps as its voxel "
                                 "subsample, drawn from afar")

    cfg = ExportConfig.from_args(argv, prog="aerotwin export")
    if cfg.format == "auto" and _ext(cfg.out) not in (".ply", ".las", ".laz"):
        print(f"aerotwin export: {cfg.out}: use .ply, .las or .laz (or --format 3dtiles OUT_DIR)", file=sys.stderr)
        return 2
    if cfg.store:
        from .store import read_records, store_path

        path = store_path(cfg.store, cfg.fleet)
        if not path.exists():
            print(f"aerotwin export: no store for fleet {cfg.fleet!r} at {path}", file=sys.stderr)
            return 1
        recs, _, torn = read_records(path)
        pts = np.concatenate([r.points for r in recs] or [np.zeros((0, 3), np.float32)])
        org = np.concatenate([r.origins for r in recs] or [np.zeros((0, 3), np.float32)])
        geo = recs[0].geo_zero if recs else None
    else:
        from aerotwin.bus_schema import MapPoints, keys
        from aerotwin.common.bus import open_session, query_all

        with open_session(cfg) as s:
            chunks = sorted((MapPoints.decode(p) for p in query_all(s, keys.map_cloud(cfg.fleet))), key=lambda c: c.chunk)
        pts = np.concatenate([c.points for c in chunks] or [np.zeros((0, 3), np.float32)])
        org = np.concatenate([c.sensor_origins for c in chunks] or [np.zeros((0, 3), np.float32)])
        geo = chunks[0].geo_zero if chunks else None
    if cfg.format == "3dtiles":
        return export_tiles(cfg, pts, geo)
    if cfg.format == "rosbag2":  # the map as one PointCloud2 in frame map (aerotwin.formats.rosbag2)
        import time

        from aerotwin.formats.rosbag2 import write_map

        if Path(cfg.out).exists():
            print(f"aerotwin export: {cfg.out}: exists (a rosbag2 is a new directory)", file=sys.stderr)
            return 2
        write_map(cfg.out, cfg.fleet, time.time(), pts)  # stamped with the export's time: the map as of now
        print(f"fleet {cfg.fleet}: exported {len(pts)} points to the rosbag2 {cfg.out} (/{cfg.fleet}/map)")
        return 0
    if _ext(cfg.out) == ".ply":
        write_ply(cfg.out, pts, org)
    else:
        write_las(cfg.out, pts, geo)
    print(f"fleet {cfg.fleet}: exported {len(pts)} points to {cfg.out}"
          + (f" (ECEF, geo zero {geo})" if geo and _ext(cfg.out) != ".ply" else ""))
    return 0


def export_tiles(cfg, points: np.ndarray, geo_zero: tuple | None) -> int:
    """``--format 3dtiles``: recon's newest mesh of every tile (its ``map/mesh/*`` queryable) plus the map
    points no mesh covers, as a 3D Tiles 1.1 tileset placed on the globe by the geographic zero."""
    from aerotwin.bus_schema import MeshTile, SchemaError, keys
    from aerotwin.common.bus import open_session, query_all
    from aerotwin.formats.tiles3d import DegenerateMesh, TilesetParams, map_tiles, write_tileset

    try:
        params = TilesetParams(leaf_max_points=cfg.tile_points, leaf_min_points=cfg.tile_min_points,
                               lod_points=cfg.lod_points)
    except ValueError as e:
        print(f"aerotwin export: {e}", file=sys.stderr)
        return 2
    meshes, bad = {}, 0
    with open_session(cfg) as s:
        for payload in query_all(s, keys.map_mesh(cfg.fleet, "*"), timeout=cfg.mesh_timeout_s):
            try:
                m = MeshTile.decode(payload)
            except SchemaError as e:
                bad += 1
                print(f"aerotwin export: a map/mesh reply rejected: {e}", file=sys.stderr)
                continue
            if m.tile not in meshes or m.version > meshes[m.tile].version:
                meshes[m.tile] = m
    if not meshes:
        print(f"aerotwin export: no mesh tiles from recon on {keys.map_mesh(cfg.fleet, '*')}: "
              "the tileset holds the points only", file=sys.stderr)
    geo = geo_zero if geo_zero is not None else next((m.geo_zero for m in meshes.values()), None)
    tiles = map_tiles(points, [{"tile": m.tile, "vertices": m.vertices, "triangles": m.triangles,
                                "normals": m.normals, "bounds": m.bounds, "version": m.version,
                                "source_points": m.source_points} for m in meshes.values()])
    try:
        ts = write_tileset(cfg.out, tiles, geo, params, extras={"fleet": cfg.fleet})
    except DegenerateMesh:
        print(f"aerotwin export: fleet {cfg.fleet}: nothing to export (no points, no mesh tiles)", file=sys.stderr)
        return 1
    full = [v["extras"]["points"] for v in ts.point_tiles.values() if v["extras"]["lod"] == "all"]
    print(f"fleet {cfg.fleet}: {cfg.out}/tileset.json: {len(ts.meshes)} mesh tiles, {len(ts.point_tiles)} point "
          f"tiles ({len(points)} map points; {len(full)} hold all their points, {min(full, default=0)}-"
          f"{max(full, default=0)} each), {len(ts.skipped)} left out"
          + (f", geo zero {tuple(geo)}" if geo else ", no geo zero: not on the globe"))
    return 0
