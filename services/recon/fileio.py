"""Point clouds in (PLY, PCD, LAS, LAZ) with their sensor origins and CRS; meshes out (PLY, GLB).

A LAS/LAZ file's CRS comes from its VLRs (the OGC WKT record, else the GeoTIFF keys; laspy + pyproj).
The reconstruction runs in a *scene frame* of metres whose axes are east, north, up (``SceneFrame``):

- ``enu``: local ENU around a geographic zero (WGS84). An input already in local ENU (``--geo-zero``)
  is used as it is; a CRS input written as 3D Tiles is converted point by point (pyproj to WGS84
  latitude, longitude; pymap3d to ENU around the WGS84 position of ``offset`` below);
- ``crs``: a projected CRS's easting, northing, height around ``offset`` (the data's minimum rounded
  down to whole thousands of CRS units, so a tile grid of whole metres in a metre CRS stays the CRS's
  grid), scaled from the CRS's units to metres:
  ``scene = (crs − offset) · [unit_m, unit_m, vertical_unit_m]``; the GLB extras carry the CRS
  (name, EPSG code where it has one, WKT), the offset and the units, and the geographic zero of the
  offset with the grid convergence there (the angle from grid north to true north), so an engine can
  place the model without a projection library;
- ``local``: no CRS and no geographic zero: ``scene = input − offset`` (TileStore keeps float32), units
  taken as metres; a GLB gets the input's own coordinates back.

Heights: a 2D CRS says nothing of z; it is taken in the horizontal unit (the LAS convention) and as
height above the WGS84 ellipsoid (a geoid model would move the model by the geoid separation, tens of
metres, never its shape).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


class CrsError(ValueError):
    """A CRS record is present but cannot be read."""


@dataclass
class Crs:
    """A file's coordinate reference system as the GLB extras carry it."""

    name: str
    wkt: str
    epsg: int | None
    unit_m: float           # metres per horizontal CRS unit
    vertical_unit_m: float  # metres per z unit
    geographic: bool        # latitude/longitude in degrees: not a metric frame

    def extras(self) -> dict:
        return {"name": self.name, "epsg": self.epsg, "wkt": self.wkt, "unit_m": self.unit_m,
                "vertical_unit_m": self.vertical_unit_m}

    def pyproj(self):
        import pyproj

        return pyproj.CRS.from_wkt(self.wkt)


def read_crs(path: str | Path) -> Crs | None:
    """The CRS of a LAS/LAZ file from its VLRs; None for other formats or a LAS without CRS records.
    Raises CrsError when a CRS record is there but does not parse."""
    path = Path(path)
    if path.suffix.lower() not in (".las", ".laz"):
        return None
    import laspy

    with laspy.open(str(path)) as f:
        header = f.header
    records = [v for v in header.vlrs if v.user_id == "LASF_Projection" and v.record_id in (2112, 34735)]
    if not records:
        return None
    try:
        crs = header.parse_crs()
    except Exception as e:  # pyproj.exceptions.CRSError and whatever a broken record raises
        raise CrsError(f"{path.name}: CRS record unreadable: {str(e).splitlines()[0][:200]}") from None
    if crs is None:
        raise CrsError(f"{path.name}: CRS records present but none names a known CRS")
    axes = crs.axis_info
    if not axes:
        raise CrsError(f"{path.name}: CRS {crs.name!r} has no axes")
    unit = float(axes[0].unit_conversion_factor)
    vunit = float(axes[2].unit_conversion_factor) if len(axes) > 2 else unit
    wkt = crs.to_wkt()
    epsg = crs.to_epsg(min_confidence=70)
    return Crs(crs.name, wkt, epsg, unit, vunit, bool(crs.is_geographic))


@dataclass
class SceneFrame:
    """How input coordinates map to the metric scene frame the reconstruction runs in (module doc)."""

    kind: str                              # "enu", "crs" or "local"
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # input coordinates of the origin
    crs: Crs | None = None
    geo_zero: tuple | None = None          # WGS84 of the scene origin, where known
    convergence_deg: float | None = None

    @staticmethod
    def choose(points: np.ndarray, crs: Crs | None, geo_zero: tuple | None = None, enu: bool = False) -> SceneFrame:
        """``geo_zero`` given: the input is local ENU around it. A CRS: ``crs`` frame, or ``enu`` when asked
        (3D Tiles) or when the CRS is geographic. Else ``local``."""
        pts = np.asarray(points, dtype=np.float64)
        centre = np.floor(pts.min(axis=0) / 1000.0) * 1000.0 if len(pts) else np.zeros(3)  # see the module doc
        if geo_zero is not None:
            return SceneFrame("enu", np.zeros(3), None, tuple(float(v) for v in geo_zero))
        if crs is None:
            return SceneFrame("local", centre)
        lat, lon, h = _to_wgs84(crs, centre[None])
        zero = (float(lat[0]), float(lon[0]), float(h[0]))
        if enu or crs.geographic:
            return SceneFrame("enu", centre, crs, zero)
        conv = None
        try:
            import pyproj

            conv = float(pyproj.Proj(crs.pyproj()).get_factors(zero[1], zero[0]).meridian_convergence)
        except Exception as e:  # a CRS pyproj reads but cannot give factors for: placement without it
            log.warning("grid convergence of %s unknown: %s", crs.name, e)
        return SceneFrame("crs", centre, crs, zero, conv)

    def to_scene(self, xyz: np.ndarray) -> np.ndarray:
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        if self.kind == "crs":
            return (p - self.offset) * self._scale()
        if self.kind == "enu" and self.crs is not None:
            import pymap3d

            lat, lon, h = _to_wgs84(self.crs, p)
            return np.column_stack(pymap3d.geodetic2enu(lat, lon, h, *self.geo_zero))
        return p - self.offset

    def from_scene(self, xyz: np.ndarray) -> np.ndarray:
        """Input coordinates of scene points (``crs`` and ``local`` frames; ``enu`` from a CRS: WGS84 back
        to the CRS)."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        if self.kind == "crs":
            return p / self._scale() + self.offset
        if self.kind == "enu" and self.crs is not None:
            import pymap3d
            import pyproj

            lat, lon, h = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], *self.geo_zero)
            tr = pyproj.Transformer.from_crs("EPSG:4326", self.crs.pyproj(), always_xy=True)
            x, y = tr.transform(lon, lat)
            return np.column_stack([x, y, np.asarray(h) / self.crs.vertical_unit_m])
        return p + self.offset

    def glb_vertices(self, scene: np.ndarray) -> np.ndarray:
        """What a GLB holds: the scene frame for ``enu`` and ``crs``; the input's own coordinates for
        ``local`` (the GLB's node translation keeps their precision; without a CRS no offset is owed)."""
        return self.from_scene(scene) if self.kind == "local" else np.asarray(scene, dtype=np.float64)

    def _scale(self) -> np.ndarray:
        return np.array([self.crs.unit_m, self.crs.unit_m, self.crs.vertical_unit_m])

    def extras(self) -> dict:
        """What the GLB/tileset extras say of this frame (besides ``geo_zero``, which the writer adds)."""
        out: dict = {"scene_frame": self.kind}
        if self.crs is not None:
            out["crs"] = self.crs.extras()
        if self.kind == "crs":
            out["offset"] = [float(v) for v in self.offset]
            out["to_crs"] = "crs = offset + scene / [unit_m, unit_m, vertical_unit_m]"
            if self.convergence_deg is not None:
                out["grid_convergence_deg"] = self.convergence_deg
        elif self.kind == "local":
            out["to_input"] = "GLB: the input's own coordinates (no CRS: not geo-referenced)"
        elif self.crs is not None:
            out["to_crs"] = "scene is local ENU around geo_zero (WGS84, ellipsoidal height)"
        return out


def _to_wgs84(crs: Crs, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat°, lon°, h m) of CRS coordinates; z scaled by the vertical unit and taken as ellipsoidal height."""
    import pyproj

    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    tr = pyproj.Transformer.from_crs(crs.pyproj(), "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(p[:, 0], p[:, 1])
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    if not (np.isfinite(lat).all() and np.isfinite(lon).all()):
        raise CrsError(f"CRS {crs.name!r}: coordinates do not transform to WGS84")
    return lat, lon, p[:, 2] * crs.vertical_unit_m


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
        from aerotwin.formats.gltf import read_glb

        v, t, _ = read_glb(path)
        return v, t
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices).astype(np.float64), np.asarray(m.triangles).astype(np.int64)


def write_mesh(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
               geo_zero: tuple | None = None, extras: dict | None = None) -> Path:
    """A mesh as GLB (``vertices`` in the scene frame, ``extras`` into the asset's extras) or PLY (vertices
    as given)."""
    path = Path(path)
    if path.suffix.lower() == ".glb":
        from aerotwin.formats.gltf import write_glb

        return write_glb(path, vertices, triangles, normals, geo_zero, name=path.stem, extras=extras)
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
