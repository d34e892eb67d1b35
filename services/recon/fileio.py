"""Point clouds in (PLY, PCD, LAS, LAZ) with their sensor origins; meshes out (PLY, GLB)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_cloud(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(points (N,3) float64, every other per-point column by name)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext in (".las", ".laz"):
        import laspy

        las = laspy.read(str(path))
        pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float64)
        cols = {}
        for name in las.point_format.dimension_names:
            if name in ("X", "Y", "Z"):
                continue
            cols[name] = np.asarray(las[name]).astype(np.float64)
        return pts, cols
    if ext in (".ply", ".pcd", ".xyz", ".pts"):
        import open3d as o3d

        pc = o3d.t.io.read_point_cloud(str(path))
        if "positions" not in pc.point:
            raise ValueError(f"{path}: no points")
        pts = pc.point.positions.numpy().astype(np.float64)
        cols = {}
        for name in pc.point:
            if name == "positions":
                continue
            a = pc.point[name].numpy()
            if a.ndim == 2 and a.shape[1] == 1:
                cols[name] = a[:, 0].astype(np.float64)
            elif name == "normals":
                cols.update({f"n{c}": a[:, i].astype(np.float64) for i, c in enumerate("xyz")})
        return pts, cols
    raise ValueError(f"{path}: unsupported point cloud format {ext!r} (PLY, PCD, LAS, LAZ)")


def read_trajectory(path: str | Path) -> np.ndarray:
    """(K,4) rows t, x, y, z, sorted by t, from a CSV or whitespace table (a header line is skipped)."""
    text = Path(path).read_text().replace(",", " ").splitlines()
    rows = []
    for line in text:
        parts = line.split()
        if not parts or line.lstrip().startswith("#"):
            continue
        try:
            rows.append([float(v) for v in parts[:4]])
        except ValueError:
            continue  # a header
    a = np.array(rows, dtype=np.float64).reshape(-1, 4)
    if len(a) < 1:
        raise ValueError(f"{path}: no 't x y z' rows")
    return a[np.argsort(a[:, 0], kind="stable")]


def origins_from_trajectory(times: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """Sensor position at each point's time, linear between trajectory samples (clamped at the ends)."""
    t = trajectory[:, 0]
    return np.stack([np.interp(times, t, trajectory[:, c]) for c in (1, 2, 3)], axis=1)


def sensor_origins(points: np.ndarray, cols: dict[str, np.ndarray], sensor_origin: str | None = None,
                   trajectory: str | None = None, origin_columns: str = "origin_x,origin_y,origin_z",
                   time_column: str = "gps_time") -> np.ndarray:
    """Each point's sensor origin: one fixed origin, a trajectory at the time column, or three columns."""
    if sensor_origin:
        o = np.array([float(v) for v in str(sensor_origin).split(",")], dtype=np.float64)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"--sensor-origin {sensor_origin!r}: expected x,y,z")
        return np.broadcast_to(o, points.shape).copy()
    if trajectory:
        if time_column not in cols:
            raise ValueError(f"--trajectory needs a per-point time column {time_column!r}; the file has {sorted(cols)}")
        return origins_from_trajectory(cols[time_column], read_trajectory(trajectory))
    names = [c.strip() for c in origin_columns.split(",")]
    missing = [c for c in names if c not in cols]
    if len(names) != 3 or missing:
        raise ValueError(f"no sensor origins: columns {missing} missing (the file has {sorted(cols)}); "
                         "give --sensor-origin x,y,z or --trajectory FILE")
    return np.stack([cols[c] for c in names], axis=1)


def write_cloud(path: str | Path, points: np.ndarray, origins: np.ndarray | None = None) -> Path:
    """A PLY with the origin columns ``origin_x/y/z``, as ``aerotwin export`` writes them and
    ``read_cloud`` + ``sensor_origins`` read them."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    if origins is not None:
        for i, c in enumerate("xyz"):
            pc.point[f"origin_{c}"] = o3d.core.Tensor(np.ascontiguousarray(origins[:, i:i + 1], dtype=np.float32))
    o3d.t.io.write_point_cloud(str(path), pc)
    return Path(path)


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path)
    if path.suffix.lower() == ".glb":
        from .gltf import read_glb

        v, t, _ = read_glb(path)
        return v, t
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices).astype(np.float64), np.asarray(m.triangles).astype(np.int64)


def write_mesh(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
               geo_zero: tuple | None = None) -> Path:
    path = Path(path)
    if path.suffix.lower() == ".glb":
        from .gltf import write_glb

        return write_glb(path, vertices, triangles, normals, geo_zero, name=path.stem)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"{path}: output must be .ply or .glb")
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    if normals is not None:
        m.vertex_normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    if not o3d.io.write_triangle_mesh(str(path), m, write_ascii=False):
        raise OSError(f"could not write {path}")
    return path
