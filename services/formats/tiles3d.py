"""The twin as OGC 3D Tiles 1.1: ``tileset.json`` plus one GLB per map tile (mesh, or points not yet meshed).

Frames. Every tile's content is in the map's local ENU frame (metres, around the geographic zero),
written by ``aerotwin.formats.gltf`` (glTF y-up; 3D Tiles clients turn it z-up, spec "glTF up axis").
The root's ``transform`` takes that frame to Earth-centred Earth-fixed (ECEF, WGS84): columns east,
north, up of the geographic zero and its ECEF position (pymap3d), so the tiles land on the globe.
Without a geographic zero the root transform is the translation by ``offset`` (the input's own
coordinates of the local origin), and the tileset shows in the input's coordinates, not on a globe.

Tree. The map tiles are leaves of a quadtree: each interior tile has at most four children, no
content, and ``refine: "ADD"`` (children add to what is drawn).

Bounding volumes: ``box`` = the axis-aligned (ENU) box of the content's vertices as written (float32
positions + node translation), padded by ``TilesetParams.box_pad_m``; an interior tile's box holds
its children's.

Geometric error (metres of error on screen if the tile is drawn but its children are not):
- a leaf: its point spacing, the median distance from each of its points to the nearest other one —
  the size of the detail its points (and the surface made from them) cannot show;
- an interior tile: the diagonal of its box, since nothing of it is drawn until it is refined;
- the tileset: the root's.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .gltf import DegenerateMesh, glb_bytes, read_glb, write_atomic

log = logging.getLogger(__name__)


@dataclass
class TilesetParams:
    """The tileset writer's defaults, each with its reason."""

    point_tile_size: float = 20.0
    """m: the grid of point-only tiles when no mesh tile gives one: recon's tile size (its --tile-size)."""
    box_pad_m: float = 0.001
    """m: bounding boxes grow by this much, so float32 rounding never puts a vertex outside its box."""
    max_children: int = 4
    """a quadtree: one interior tile per 2 × 2 block."""
    min_spacing_m: float = 0.001
    """m: the smallest geometric error a leaf gets (coincident points give a spacing of 0)."""


@dataclass
class TileInput:
    """One map tile to write: a mesh (``triangles`` given) or a point set (``triangles`` None), in the
    map's ENU frame. ``points`` are the map points the tile holds, for its spacing (default: vertices)."""

    tile: str
    vertices: np.ndarray
    triangles: np.ndarray | None = None
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    points: np.ndarray | None = None
    extras: dict = field(default_factory=dict)


def enu_to_ecef(geo_zero: tuple) -> np.ndarray:
    """4×4 matrix taking local ENU (east, north, up; m) around ``geo_zero`` (lat°, lon°, h m, WGS84) to
    ECEF: columns are the unit east, north and up vectors at the zero, and its ECEF position."""
    import pymap3d

    lat, lon, h = (float(v) for v in geo_zero)
    o = np.array(pymap3d.geodetic2ecef(lat, lon, h))
    e = np.array(pymap3d.enu2ecef(1.0, 0.0, 0.0, lat, lon, h)) - o
    n = np.array(pymap3d.enu2ecef(0.0, 1.0, 0.0, lat, lon, h)) - o
    u = np.array(pymap3d.enu2ecef(0.0, 0.0, 1.0, lat, lon, h)) - o
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = e, n, u, o
    return m


def point_spacing(points: np.ndarray, floor: float = TilesetParams.min_spacing_m) -> float:
    """Median nearest-neighbour distance of the points (m), at least ``floor``."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return float(floor)
    d, _ = cKDTree(p).query(p, k=2)
    return max(float(np.median(d[:, 1])), float(floor))


def _box(lo: np.ndarray, hi: np.ndarray) -> list[float]:
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return [*map(float, c), float(h[0]), 0.0, 0.0, 0.0, float(h[1]), 0.0, 0.0, 0.0, float(h[2])]


def _quadtree(leaves: list[dict], max_children: int) -> dict:
    """Group leaves (each with '_lo', '_hi') into interior tiles of at most ``max_children``."""
    if len(leaves) <= max_children:
        kids = leaves
    else:
        c = np.array([0.5 * (t["_lo"] + t["_hi"]) for t in leaves])
        mx, my = np.median(c[:, 0]), np.median(c[:, 1])
        quads = [[t for t, p in zip(leaves, c) if (p[0] < mx) == a and (p[1] < my) == b]
                 for a in (True, False) for b in (True, False)]
        quads = [q for q in quads if q]
        if len(quads) == 1:  # all centres on one side of both medians (ties): split the list in two
            half = len(leaves) // 2
            order = np.lexsort((c[:, 1], c[:, 0]))
            quads = [[leaves[i] for i in order[:half]], [leaves[i] for i in order[half:]]]
        kids = [_quadtree(q, max_children) if len(q) > 1 else q[0] for q in quads]
    lo = np.min([k["_lo"] for k in kids], axis=0)
    hi = np.max([k["_hi"] for k in kids], axis=0)
    return {"_lo": lo, "_hi": hi, "boundingVolume": {"box": _box(lo, hi)},
            "geometricError": float(np.linalg.norm(hi - lo)), "refine": "ADD", "children": kids}


def _strip(node: dict) -> dict:
    node.pop("_lo", None)
    node.pop("_hi", None)
    for k in node.get("children", []):
        _strip(k)
    return node


class Tileset:
    """A tileset folder kept current tile by tile: ``put`` writes one tile's GLB, ``write`` the JSON.

    Bad tiles never stop the rest: a tile whose mesh degenerates (no triangle with an area, no finite
    vertex) is logged in one line and written as its points if it has any, else left out."""

    def __init__(self, folder: str | Path, geo_zero: tuple | None = None, params: TilesetParams | None = None,
                 extras: dict | None = None, offset: np.ndarray | None = None, content: str = "tiles/{tile}.glb"):
        self.folder = Path(folder)
        self.content = content  # each tile's GLB, relative to the folder
        self.offset = np.zeros(3) if offset is None else np.asarray(offset, np.float64).reshape(3)
        self.params = params or TilesetParams()
        self.geo_zero = None if geo_zero is None else tuple(float(v) for v in geo_zero)
        self.extras = dict(extras or {})
        self.leaves: dict[str, dict] = {}
        self.skipped: list[str] = []

    def put(self, t: TileInput) -> str | None:
        """Write one tile's content (replacing its previous version); returns 'mesh', 'points' or None."""
        spacing_from = t.points if t.points is not None and len(t.points) else t.vertices
        kind, data = None, None
        meta = {"tile": t.tile, **t.extras}
        if t.triangles is not None:
            try:
                data, kind = glb_bytes(t.vertices, t.triangles, t.normals, self.geo_zero, t.tile,
                                       {**meta, "content": "mesh"}, t.colors), "mesh"
            except DegenerateMesh as e:
                if t.points is None or not len(t.points):
                    self._skip(t.tile, f"degenerate mesh ({e}) and no points")
                    return None
                log.warning("3D Tiles: tile %s: degenerate mesh (%s): written as its points", t.tile, e)
        if data is None:
            pts = t.points if t.triangles is not None else t.vertices
            if pts is None or not len(pts):
                self._skip(t.tile, "no points")
                return None
            try:
                data, kind = glb_bytes(pts, None, None, self.geo_zero, t.tile, {**meta, "content": "points"},
                                       t.colors if t.triangles is None else None), "points"
            except DegenerateMesh as e:
                self._skip(t.tile, str(e))
                return None
        v, _, _ = read_glb(data)  # the box holds exactly what a client reads back
        pad = self.params.box_pad_m
        uri = self.content.format(tile=t.tile)
        write_atomic(self.folder / uri, data)
        self.leaves[t.tile] = {
            "_lo": v.min(axis=0) - pad, "_hi": v.max(axis=0) + pad,
            "boundingVolume": {"box": _box(v.min(axis=0) - pad, v.max(axis=0) + pad)},
            "geometricError": point_spacing(spacing_from, self.params.min_spacing_m),
            "content": {"uri": uri}, "extras": {"tile": t.tile, "content": kind}}
        return kind

    def _skip(self, tile: str, why: str) -> None:
        self.skipped.append(tile)
        self.leaves.pop(tile, None)
        log.warning("3D Tiles: tile %s left out: %s", tile, why)

    def transform(self) -> np.ndarray:
        if self.geo_zero is not None:
            return enu_to_ecef(self.geo_zero)
        m = np.eye(4)
        m[:3, 3] = self.offset
        return m

    def write(self) -> Path:
        """(Re)write ``tileset.json`` for the tiles put so far."""
        if not self.leaves:
            raise DegenerateMesh("no tile to write")
        leaves = [dict(v) for _, v in sorted(self.leaves.items())]
        root = _quadtree(leaves, self.params.max_children) if len(leaves) > 1 else leaves[0]
        root = dict(root)
        root["refine"] = "ADD"
        root["transform"] = [float(x) for x in self.transform().T.ravel()]  # column-major
        root = _strip(json.loads(json.dumps(root, default=lambda a: a.tolist())))
        doc = {"asset": {"version": "1.1", "generator": "aerotwin",
                         "extras": {"frame": "tile contents in local ENU (m); root transform ENU -> ECEF (WGS84)"
                                    if self.geo_zero else "tile contents in the input's own frame (not on a globe)",
                                    **({"geo_zero": {"lat_deg": self.geo_zero[0], "lon_deg": self.geo_zero[1],
                                                     "h_m": self.geo_zero[2]}} if self.geo_zero else {}),
                                    **self.extras}},
               "geometricError": root["geometricError"], "root": root}
        return write_atomic(self.folder / "tileset.json", json.dumps(doc, indent=1).encode())


def map_tiles(points: np.ndarray, meshes: list[dict],
              tile_size: float = TilesetParams.point_tile_size) -> list[TileInput]:
    """The twin as tiles: every mesh tile, plus the map points no mesh covers as point tiles.

    ``meshes``: dicts with ``tile``, ``vertices``, ``triangles``, optional ``normals``, and ``bounds``
    [xmin, ymin, xmax, ymax] (recon's MeshTile fields). A point inside a mesh tile's bounds belongs to
    that mesh (the viewer hides those points under the mesh) and counts for its spacing; the others are
    cut into point tiles on the meshes' grid (their bounds' width) or, without meshes, ``tile_size``,
    named ``ix_iy`` as recon names its tiles."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    out, free = [], np.ones(len(pts), bool)
    for m in meshes:
        b = np.asarray(m["bounds"], dtype=np.float64)
        inside = (pts[:, 0] >= b[0]) & (pts[:, 0] < b[2]) & (pts[:, 1] >= b[1]) & (pts[:, 1] < b[3])
        free &= ~inside
        out.append(TileInput(str(m["tile"]), np.asarray(m["vertices"]), np.asarray(m["triangles"]),
                             m.get("normals"), points=pts[inside] if inside.any() else None,
                             extras={k: m[k] for k in ("version", "source_points") if k in m}))
    if meshes:
        tile_size = float(np.median([m["bounds"][2] - m["bounds"][0] for m in meshes]))
    rest = pts[free]
    if len(rest):
        ij = np.floor(rest[:, :2] / tile_size).astype(np.int64)
        keys, inv = np.unique(ij, axis=0, return_inverse=True)
        taken = {t.tile for t in out}
        for k, key in enumerate(keys):
            name = f"{int(key[0])}_{int(key[1])}"
            out.append(TileInput(name if name not in taken else f"{name}_points", rest[inv.ravel() == k]))
    return out


def write_tileset(folder: str | Path, tiles: list[TileInput], geo_zero: tuple | None = None,
                  params: TilesetParams | None = None, extras: dict | None = None,
                  offset: np.ndarray | None = None) -> Tileset:
    """Write every tile, then ``tileset.json``; returns the Tileset (``leaves``, ``skipped``)."""
    ts = Tileset(folder, geo_zero, params, extras, offset)
    for t in tiles:
        ts.put(t)
    ts.write()
    return ts
