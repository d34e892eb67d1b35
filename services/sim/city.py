"""The city: a seeded procedural layout, or a real one from a mesh file or GeoJSON footprints, as ONE
static triangle mesh in a pybullet DIRECT client.

One mesh rather than one body per building: ray casts measured about 1.7× faster with the same hits,
because Bullet walks one BVH instead of a broad phase of many bodies.

The procedural layout: a grid of blocks separated by streets; each block is cut into plots; a plot
holds a building (box, L-shape or round tower, set back from the street, of varied height) or is
open ground (a small park with trees); street poles line the blocks. Everything is drawn from one
``np.random.Generator`` seeded with ``city_seed``, so a seed is a city.
"""

from __future__ import annotations

import json
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aerotwin.core.scenario import SCENARIO

log = logging.getLogger(__name__)


@dataclass
class CityMesh:
    """Ground-truth surfaces (world ENU) and the flyable area ``bounds`` = [xmin, ymin, zmin, xmax, ymax, zmax]."""

    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int32, counter-clockwise seen from outside
    bounds: np.ndarray  # (6,) float64
    n_buildings: int = 0
    groups: np.ndarray | None = None  # (T,) int32: which object (0 = ground, then buildings, trees, poles)

    def export_ply(self, path: str | Path) -> Path:
        """Write the mesh as a binary little-endian PLY (for accuracy scoring against the map)."""
        path = Path(path)
        v = np.ascontiguousarray(self.vertices, "<f4")
        t = np.ascontiguousarray(self.triangles, "<i4")
        header = ("ply\nformat binary_little_endian 1.0\ncomment aerotwin sim city, world ENU metres\n"
                  f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
                  f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n")
        faces = np.empty(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        faces["n"], faces["i"] = 3, t
        with open(path, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(v.tobytes())
            f.write(faces.tobytes())
        return path


# ---------------------------------------------------------------- primitives

def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear clipping of a simple polygon (K, 2), any orientation; returns (K-2, 3) indices, CCW from +z."""
    poly = np.asarray(poly, float)
    idx = list(range(len(poly)))
    if _signed_area(poly) < 0:
        idx.reverse()
    out = []
    guard = 0
    while len(idx) > 3 and guard < 10 * len(poly) ** 2:
        guard += 1
        k = len(idx)
        for j in range(k):
            a, b, c = idx[j - 1], idx[j], idx[(j + 1) % k]
            pa, pb, pc = poly[a], poly[b], poly[c]
            if _cross(pb - pa, pc - pb) <= 1e-12:  # reflex or degenerate corner: not an ear
                continue
            others = [poly[i] for i in idx if i not in (a, b, c)]
            if any(_in_triangle(q, pa, pb, pc) for q in others):
                continue
            out.append((a, b, c))
            idx.pop(j)
            break
        else:  # no ear found (self-touching input): fan the rest rather than loop
            break
    for j in range(1, len(idx) - 1):
        out.append((idx[0], idx[j], idx[j + 1]))
    return np.array(out, dtype=np.int32).reshape(-1, 3)


def _cross(u: np.ndarray, v: np.ndarray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _in_triangle(q, a, b, c) -> bool:
    d1, d2, d3 = _cross(b - a, q - a), _cross(c - b, q - b), _cross(a - c, q - c)
    return d1 >= 0 and d2 >= 0 and d3 >= 0


def prism(footprint: np.ndarray, z0: float, z1: float, bottom: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A vertical extrusion of a simple polygon (K, 2) from z0 to z1: walls, roof, optional floor."""
    fp = np.asarray(footprint, float)
    if _signed_area(fp) < 0:
        fp = fp[::-1]
    k = len(fp)
    lo = np.column_stack([fp, np.full(k, z0)])
    hi = np.column_stack([fp, np.full(k, z1)])
    v = np.vstack([lo, hi])
    i = np.arange(k)
    j = (i + 1) % k
    walls = np.vstack([np.column_stack([i, j, k + j]), np.column_stack([i, k + j, k + i])])  # outward for CCW
    roof = triangulate_polygon(fp) + k
    tris = [walls, roof]
    if bottom:
        tris.append((triangulate_polygon(fp))[:, ::-1])
    return v, np.vstack(tris).astype(np.int32)


def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _ngon(cx, cy, r, k, phase=0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(k) / k
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


class _MeshBuilder:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.t: list[np.ndarray] = []
        self.g: list[np.ndarray] = []
        self.n = 0
        self.group = 0

    def next_object(self) -> None:
        """The primitives added from now on belong to a new object (a building, a tree, a pole)."""
        self.group += 1

    def add(self, v: np.ndarray, t: np.ndarray) -> None:
        self.v.append(v)
        self.t.append(t + self.n)
        self.g.append(np.full(len(t), self.group, np.int32))
        self.n += len(v)

    def build(self) -> tuple[np.ndarray, np.ndarray]:
        return np.vstack(self.v).astype(np.float64), np.vstack(self.t).astype(np.int32)

    def groups(self) -> np.ndarray:
        return np.concatenate(self.g)


def _ground(b: _MeshBuilder, x0, y0, x1, y1) -> None:
    b.add(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))


# ---------------------------------------------------------------- procedural city

def generate_city(seed: int, size: float = SCENARIO.city_size, block: float = 30.0, street: float = 10.0,
                  height_range: tuple[float, float] = (6.0, 40.0), ceiling: float = SCENARIO.ceiling, open_fraction: float = 0.15,
                  trees: bool = True, poles: bool = True, ground_margin: float = 150.0) -> CityMesh:
    """A seeded city of ``size`` × ``size`` metres centred on the world origin.

    Blocks of ``block`` metres between streets of ``street`` metres; heights drawn log-uniformly in
    ``height_range`` (downtowns have many low and few tall buildings); ``open_fraction`` of the plots
    are open ground. The flyable area is the city's square, from the ground to ``ceiling``. The ground
    plane extends ``ground_margin`` beyond it so long-range presets see ground, not void.
    """
    rng = np.random.default_rng(seed)
    half = size / 2.0
    b = _MeshBuilder()
    _ground(b, -half - ground_margin, -half - ground_margin, half + ground_margin, half + ground_margin)
    pitch = block + street
    n_blocks = max(1, int(size // pitch))
    offset = -half + (size - n_blocks * pitch + street) / 2.0  # centre the grid, streets on every side
    n_buildings = 0
    lo, hi = np.log(height_range[0]), np.log(height_range[1])
    for bi in range(n_blocks):
        for bj in range(n_blocks):
            bx0, by0 = offset + bi * pitch, offset + bj * pitch
            nx, ny = rng.integers(1, 3), rng.integers(1, 3)  # 1 or 2 plots per side
            px, py = block / nx, block / ny
            for ix in range(nx):
                for iy in range(ny):
                    x0, y0 = bx0 + ix * px, by0 + iy * py
                    x1, y1 = x0 + px, y0 + py
                    if rng.random() < open_fraction:
                        if trees:
                            for _ in range(rng.integers(1, 4)):
                                b.next_object()
                                _tree(b, rng, rng.uniform(x0 + 2.5, x1 - 2.5), rng.uniform(y0 + 2.5, y1 - 2.5))
                        continue
                    h = float(np.exp(rng.uniform(lo, hi)))
                    b.next_object()
                    _building(b, rng, x0, y0, x1, y1, h)
                    n_buildings += 1
            if poles:
                for _ in range(rng.integers(1, 4)):  # poles on the block's kerb
                    side = rng.integers(4)
                    s = rng.uniform(0.1, 0.9) * block
                    kerb = 1.0
                    b.next_object()
                    cx, cy = [(bx0 + s, by0 - kerb), (bx0 + s, by0 + block + kerb),
                              (bx0 - kerb, by0 + s), (bx0 + block + kerb, by0 + s)][side]
                    b.add(*prism(_rect(cx - 0.1, cy - 0.1, cx + 0.1, cy + 0.1), 0.0, rng.uniform(6.0, 9.0)))
    v, t = b.build()
    bounds = np.array([-half, -half, 0.0, half, half, ceiling])
    log.info("city seed %d: %d buildings, %d triangles, %.0f m square", seed, n_buildings, len(t), size)
    return CityMesh(v, t, bounds, n_buildings, b.groups())


def _building(b: _MeshBuilder, rng: np.random.Generator, x0, y0, x1, y1, h: float) -> None:
    setback = rng.uniform(1.0, 3.0)
    x0, y0, x1, y1 = x0 + setback, y0 + setback, x1 - setback, y1 - setback
    w, d = x1 - x0, y1 - y0
    kind = rng.choice(3, p=[0.6, 0.25, 0.15])
    if kind == 0 or min(w, d) < 6.0:  # box, not always filling the plot
        fw, fd = w * rng.uniform(0.6, 1.0), d * rng.uniform(0.6, 1.0)
        cx, cy = rng.uniform(x0 + fw / 2, x1 - fw / 2), rng.uniform(y0 + fd / 2, y1 - fd / 2)
        b.add(*prism(_rect(cx - fw / 2, cy - fd / 2, cx + fw / 2, cy + fd / 2), 0.0, h))
    elif kind == 1:  # L-shape: the plot minus one corner
        cx, cy = x0 + w * rng.uniform(0.4, 0.7), y0 + d * rng.uniform(0.4, 0.7)
        corner = rng.integers(4)
        poly = {0: [[x0, y0], [x1, y0], [x1, cy], [cx, cy], [cx, y1], [x0, y1]],
                1: [[x0, y0], [x1, y0], [x1, y1], [cx, y1], [cx, cy], [x0, cy]],
                2: [[x0, y0], [cx, y0], [cx, cy], [x1, cy], [x1, y1], [x0, y1]],
                3: [[cx, y0], [x1, y0], [x1, y1], [x0, y1], [x0, cy], [cx, cy]]}[int(corner)]
        b.add(*prism(np.array(poly, float), 0.0, h))
    else:  # round tower (12-gon) on a low podium
        r = 0.5 * min(w, d) * rng.uniform(0.6, 0.95)
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        podium = min(h, rng.uniform(3.0, 6.0))
        b.add(*prism(_rect(x0, y0, x1, y1), 0.0, podium))
        b.add(*prism(_ngon(cx, cy, r, 12), podium, max(h, podium + 3.0)))


def _tree(b: _MeshBuilder, rng: np.random.Generator, x: float, y: float) -> None:
    trunk = rng.uniform(2.0, 3.5)
    b.add(*prism(_ngon(x, y, 0.2, 6), 0.0, trunk))
    r = rng.uniform(1.2, 2.5)
    b.add(*prism(_ngon(x, y, r, 8, np.pi / 8), trunk, trunk + rng.uniform(2.0, 4.0), bottom=True))


# ---------------------------------------------------------------- real cities

def load_mesh(path: str | Path, ceiling_margin: float = 10.0, ground: bool = True,
              up_axis: str | None = None) -> CityMesh:
    """A city from a mesh file (OBJ/PLY/GLB/...: whatever trimesh reads), metres, x east.

    ``up_axis`` 'z' (ENU as is) or 'y' (+y up, +z toward the viewer: glTF's convention by its
    specification, so the default for .glb/.gltf; (x, y, z) becomes (x, −z, y)). The flyable area is
    the mesh's footprint from its lowest point to ``ceiling_margin`` above its top."""
    import trimesh

    path = Path(path)
    if up_axis is None:
        up_axis = "y" if path.suffix.lower() in (".glb", ".gltf") else "z"
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis {up_axis!r}: 'y' or 'z'")
    scene = trimesh.load(str(path), force="mesh")
    v = np.asarray(scene.vertices, float)
    t = np.asarray(scene.faces, np.int32)
    if len(t) == 0:
        raise ValueError(f"{path}: no triangles")
    if up_axis == "y":
        v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])
    lo, hi = v.min(0), v.max(0)
    bounds = np.array([lo[0], lo[1], lo[2], hi[0], hi[1], hi[2] + ceiling_margin])
    if ground:  # a ground plane under the footprint, so a mesh of walls alone still has a floor
        b = _MeshBuilder()
        b.add(v, t)
        _ground(b, lo[0] - 50, lo[1] - 50, hi[0] + 50, hi[1] + 50)
        b.v[-1][:, 2] = lo[2]
        v, t = b.build()
    log.info("city from %s: %d vertices, %d triangles", path, len(v), len(t))
    return CityMesh(v, t, bounds)


def load_geojson(path: str | Path, geo_zero: tuple[float, float, float] | None = None, default_height: float = 10.0,
                 level_height: float = 3.0, margin: float = 20.0, ceiling_margin: float = 10.0) -> CityMesh:
    """Buildings from GeoJSON footprints (Polygon / MultiPolygon features) extruded to their height.

    Height from the feature's ``height`` (m), ``building:height``, or ``building:levels`` ×
    ``level_height``, else ``default_height``. Coordinates are WGS84 lon/lat (RFC 7946), converted to
    local ENU around ``geo_zero`` (default: the centroid of all footprints at h=0); if they are not
    valid lon/lat they are taken as metres already.
    """
    data = json.loads(Path(path).read_text())
    feats = data.get("features", [data] if data.get("type") == "Feature" else [])
    rings: list[tuple[np.ndarray, float]] = []
    for f in feats:
        g = f.get("geometry") or {}
        props = f.get("properties") or {}
        polys = [g["coordinates"]] if g.get("type") == "Polygon" else g.get("coordinates", []) if g.get(
            "type") == "MultiPolygon" else []
        h = _height(props, default_height, level_height)
        for poly in polys:
            ring = np.asarray(poly[0], float)[:, :2]  # outer ring; courtyards (holes) are filled
            if len(ring) > 1 and np.allclose(ring[0], ring[-1]):
                ring = ring[:-1]
            if len(ring) >= 3:
                rings.append((ring, h))
    if not rings:
        raise ValueError(f"{path}: no Polygon/MultiPolygon features")
    allpts = np.vstack([r for r, _ in rings])
    lonlat = np.all(np.abs(allpts[:, 0]) <= 180) and np.all(np.abs(allpts[:, 1]) <= 90)
    if lonlat:
        import pymap3d

        if geo_zero is None:
            geo_zero = (float(allpts[:, 1].mean()), float(allpts[:, 0].mean()), 0.0)
        conv = []
        for ring, h in rings:
            e, n, _ = pymap3d.geodetic2enu(ring[:, 1], ring[:, 0], np.full(len(ring), geo_zero[2]), *geo_zero)
            conv.append((np.column_stack([e, n]), h))
        rings = conv
    b = _MeshBuilder()
    xy = np.vstack([r for r, _ in rings])
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    _ground(b, lo[0] - 50, lo[1] - 50, hi[0] + 50, hi[1] + 50)
    for ring, h in rings:
        b.add(*prism(ring, 0.0, h))
    v, t = b.build()
    top = max(h for _, h in rings)
    log.info("city from %s: %d footprints", path, len(rings))
    return CityMesh(v, t, np.array([lo[0], lo[1], 0.0, hi[0], hi[1], top + ceiling_margin]), len(rings))


def _height(props: dict, default: float, level_height: float) -> float:
    for k in ("height", "building:height"):
        if k in props:
            try:
                return float(str(props[k]).rstrip(" m"))
            except ValueError:
                pass
    if "building:levels" in props:
        try:
            return float(props["building:levels"]) * level_height
        except ValueError:
            pass
    return default


def load_city(spec: str | Path, **kw) -> CityMesh:
    """A mesh file or a .geojson/.json footprint file, by suffix."""
    p = Path(spec)
    if p.suffix.lower() in (".geojson", ".json"):
        return load_geojson(p, **kw)
    return load_mesh(p, **kw)


# ---------------------------------------------------------------- the pybullet scene

class BulletScene:
    """One DIRECT pybullet client holding the city as one static concave triangle mesh.

    Each sim (and each gymnasium env) owns its own client, so several in one process share nothing.
    """

    def __init__(self, city: CityMesh):
        import pybullet as p

        self._p = p
        self.city = city
        self.client = p.connect(p.DIRECT)
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=city.vertices.tolist(),
                                       indices=city.triangles.ravel().tolist(), flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
                                       physicsClientId=self.client)
        if shape < 0:
            raise RuntimeError("pybullet could not build the city mesh")
        self.body = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, physicsClientId=self.client)
        self._spheres: dict[float, int] = {}
        # pybullet has a fixed number of client slots: give this one back even if close() is never called.
        self._finalizer = weakref.finalize(self, _disconnect, p, self.client)

    def sphere_hits(self, center: np.ndarray, radius: float) -> bool:
        """Does a sphere at ``center`` touch or cross a city surface?"""
        p = self._p
        sh = self._spheres.get(radius)
        if sh is None:
            sh = self._spheres[radius] = p.createCollisionShape(p.GEOM_SPHERE, radius=radius,
                                                                physicsClientId=self.client)
        res = p.getClosestPoints(bodyA=-1, bodyB=self.body, distance=0.0, collisionShapeA=sh,
                                 collisionShapePositionA=[float(c) for c in center], physicsClientId=self.client)
        return len(res) > 0

    def segment_hit(self, a: np.ndarray, b: np.ndarray) -> float | None:
        """Fraction along a→b of the first surface crossed, or None."""
        r = self._p.rayTest([float(x) for x in a], [float(x) for x in b], physicsClientId=self.client)[0]
        return None if r[0] < 0 else float(r[2])

    def close(self) -> None:
        self._finalizer()


def _disconnect(p, client: int) -> None:
    try:
        p.disconnect(physicsClientId=client)
    except Exception:  # already gone (interpreter shutdown)
        pass
