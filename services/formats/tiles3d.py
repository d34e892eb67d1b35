"""The twin as OGC 3D Tiles 1.1: ``tileset.json`` plus GLB tiles (recon's meshes, and the map's points
in a level-of-detail tree).

Frames. Every tile's content is in the map's local ENU frame (metres, around the geographic zero),
written by ``aerotwin.formats.gltf`` (glTF y-up; 3D Tiles clients turn it z-up, spec "glTF up axis").
The root's ``transform`` takes that frame to Earth-centred Earth-fixed (ECEF, WGS84): columns east,
north, up of the geographic zero and its ECEF position (pymap3d), so the tiles land on the globe.
Without a geographic zero the root transform is the translation by ``offset`` (the input's own
coordinates of the local origin), and the tileset shows in the input's coordinates, not on a globe.

Tree (adaptive, split by point count; the Potree / Entwine layout in 3D Tiles terms). The points no mesh
covers are pooled and cut by a quadtree over the map (east, north): a node whose points fit the leaf
budget (``TilesetParams.leaf_max_points``) is a leaf holding them all; a larger one keeps a voxel
subsample of its points (about ``lod_points``: per voxel the point nearest the voxel's centre, voxels
anchored at the node's corner, so the subsample is deterministic and spatially uniform) and hands the rest
to its four quadrants, each squared to its own points (so empty space costs no level). A quadrant left
with fewer than ``leaf_min_points`` is not made a tile: its points stay in the parent's content (a
sparse file never becomes thousands of tiles of a few points). Every point is in exactly one tile, and
every tile has ``refine: "ADD"``: a client draws a parent's subsample from afar and adds its children's
points as it comes closer (``REPLACE`` would need each parent's points again in its children).

Meshes (recon's tiles, one leaf each) go down the same quadtree by their centres and hang under the
node where they stop: a node also splits while it holds more than ``max_children`` meshes, so a fully
meshed city is a quadtree of mesh leaves. Meshes have no coarser level (no simplified parent meshes):
they are drawn once their parent is refined.

Bounding volumes: ``box`` = the axis-aligned (ENU) box of the content's vertices as written (float32
positions + node translation), padded by ``TilesetParams.box_pad_m``, grown to hold its children's boxes.

Geometric error (metres of error on screen if the tile is drawn but its children are not):
- a tile with content: its point spacing, the median distance from each of its points to the nearest
  other one (a mesh: the spacing of the map points it was made from; a parent: its subsample's spacing,
  the detail the subsample cannot show);
- a tile without content (a node of meshes only): the diagonal of its box, nothing of it is drawn;
- never less than any child's (so refining never claims to add error);
- the tileset: the root's box diagonal (nothing drawn at all).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .gltf import ENU_TO_GLTF, DegenerateMesh, glb_bytes, read_glb, write_atomic

log = logging.getLogger(__name__)


@dataclass
class TilesetParams:
    """The tileset writer's defaults, each with its reason."""

    point_tile_size: float = 20.0
    """m: recon's tile size (its --tile-size): the grid the viewer and the Foxglove bridge file points on."""
    box_pad_m: float = 0.001
    """m: bounding boxes grow by this much, so float32 rounding never puts a vertex outside its box."""
    max_children: int = 4
    """meshes a quadtree node holds before it splits: one node per 2 × 2 block of recon's tiles."""
    min_spacing_m: float = 0.001
    """m: the smallest geometric error a tile gets (coincident points give a spacing of 0)."""
    leaf_max_points: int = 20_000
    """a point tile with more is split: a GLB of ~0.3 MB that CesiumJS decodes in a frame or two."""
    leaf_min_points: int = 200
    """no point tile with fewer (its points stay in the parent): recon's minimum points per tile
    (its --min-points), below which a tile is too sparse to be a surface either."""
    lod_points: int = 5_000
    """points a parent keeps as its subsample: a quarter of a leaf, so the four children a parent refines to
    each add about what it showed."""
    min_cell_m: float = 0.05
    """m: a node narrower than this is not split, however many points it holds (coincident returns)."""

    def __post_init__(self):
        merged = self.lod_points + 4 * (self.leaf_min_points - 1)  # the most a parent's content holds
        if not 1 <= self.leaf_min_points <= self.lod_points or merged > self.leaf_max_points:
            raise ValueError(f"tileset params: need 1 <= leaf_min_points ({self.leaf_min_points}) <= lod_points "
                             f"({self.lod_points}) and lod_points + 4 (leaf_min_points - 1) = {merged} <= "
                             f"leaf_max_points ({self.leaf_max_points}): a parent is a tile too")


@dataclass
class TileInput:
    """One map tile to write: a mesh (``triangles`` given) or a point set (``triangles`` None), in the
    map's ENU frame. ``points`` are the map points the tile holds, for its spacing (default: vertices).
    A point set joins the tileset's pool of points, which ``Tileset.write`` cuts into its own tiles."""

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


SPACING_SAMPLE = 4096
"""points whose nearest neighbour the spacing's median is taken over (every k-th point): its standard error is
about 2% of the spacing, and a tile of 20,000 points costs a fifth of the queries."""


def point_spacing(points: np.ndarray, floor: float = TilesetParams.min_spacing_m) -> float:
    """Median nearest-neighbour distance of the points (m), at least ``floor``: over every point, or over
    ``SPACING_SAMPLE`` of them evenly strided (each one's neighbour still searched among all)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return float(floor)
    probe = p[::-(-len(p) // SPACING_SAMPLE)]
    d, _ = cKDTree(p).query(probe, k=2)
    return max(float(np.median(d[:, 1])), float(floor))


def _box(lo: np.ndarray, hi: np.ndarray) -> list[float]:
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return [*map(float, c), float(h[0]), 0.0, 0.0, 0.0, float(h[1]), 0.0, 0.0, 0.0, float(h[2])]


def _voxels(rel: np.ndarray, edge: float) -> tuple[int, np.ndarray, np.ndarray]:
    """(occupied voxels, each point's voxel (int, 3), each point's voxel number 0..occupied-1)."""
    key = np.floor(rel / edge).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:
        _, inverse = np.unique(np.ravel_multi_index(key.T, dims), return_inverse=True)
    else:  # too many voxels for one int64 number
        _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    return int(inverse.max()) + 1, key, inverse


SEARCH_SAMPLE = 65_536
"""points (every k-th) the voxel edge is searched on before one pass over all of a large node's points."""


def _edge_search(rel: np.ndarray, edge: float, budget: int) -> float:
    """The finest voxel edge (from ``edge``) at which ``rel`` occupies at most ``budget`` voxels, at least half
    of them where the points allow."""
    fine, best = None, None  # an edge with too many voxels; the finest edge found within the budget
    for _ in range(30):
        count = _voxels(rel, edge)[0]
        if count > budget:
            fine = edge
        else:
            best = edge
            if count >= budget / 2 or edge < 1e-6:
                break
        if best is None:
            edge *= max(np.sqrt(count / budget), 1.05)
        elif fine is None:
            edge /= max(np.sqrt(budget / count), 1.05)
        else:
            edge = np.sqrt(fine * best)
            if fine / best > 0.98:
                break
    return best if best is not None else edge


def voxel_subsample(points: np.ndarray, budget: int, corner: np.ndarray, width: float, least: int = 0) -> np.ndarray:
    """Indices (sorted) of at most ``budget`` points, one per occupied cubic voxel: the point nearest its
    voxel's centre (ties: the first). Voxels are anchored at ``corner``; their edge is searched (from
    ``width / sqrt(budget)``, what a surface over a square of that width needs) until between half the
    budget and the budget are occupied, so points packed in a corner of the square still get their share
    (searched on ``SEARCH_SAMPLE`` strided points, then checked, and coarsened if need be, on all).
    Fewer than ``least`` (<= budget): topped up with each voxel's second-nearest point, then third…"""
    p = np.asarray(points, np.float64)
    if len(p) <= budget:
        return np.arange(len(p))
    rel = p - np.asarray(corner, np.float64)
    edge = max(float(width), 1e-6) / np.sqrt(budget)
    if len(rel) > 2 * SEARCH_SAMPLE:
        edge = _edge_search(rel[::len(rel) // SEARCH_SAMPLE], edge, budget)
    edge = _edge_search(rel, edge, budget)
    count, key, inverse = _voxels(rel, edge)
    d = ((rel - (key + 0.5) * edge) ** 2).sum(axis=1) / (0.75 * edge * edge)  # 0 at the centre, < 1 in the voxel
    order = np.argsort(inverse + np.minimum(d, 0.999), kind="stable")  # by voxel, nearest its centre first
    vox = inverse[order]
    first = np.r_[True, vox[1:] != vox[:-1]]
    if count >= min(int(least), budget):
        return np.sort(order[first])
    starts = np.flatnonzero(first)
    rank = np.arange(len(p)) - np.repeat(starts, np.diff(np.r_[starts, len(p)]))  # 0 = nearest in its voxel
    return np.sort(order[np.lexsort((vox, rank))[:min(int(least), budget)]])


def _square(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """(corner, width) of the square over the xy of a box, centred on it."""
    width = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    c = 0.5 * (lo[:2] + hi[:2])
    return c - 0.5 * width, width


class Tileset:
    """A tileset folder kept current tile by tile: ``put`` writes one mesh tile's GLB (or pools a point
    tile's points), ``write`` cuts the pooled points into their level-of-detail tiles and writes the JSON.

    Bad tiles never stop the rest: a tile whose mesh degenerates (no triangle with an area, no finite
    vertex) is logged in one line and its points join the pool if it has any, else it is left out.

    ``leaves``: every content tile of the last ``write`` (mesh tiles by their name, point tiles by their
    quadtree path ``p``, ``p0``, ``p03``…); ``meshes``: the mesh tiles put; ``skipped``: tiles left out."""

    def __init__(self, folder: str | Path, geo_zero: tuple | None = None, params: TilesetParams | None = None,
                 extras: dict | None = None, offset: np.ndarray | None = None, content: str = "tiles/{tile}.glb"):
        self.folder = Path(folder)
        self.content = content  # each tile's GLB, relative to the folder
        self.offset = np.zeros(3) if offset is None else np.asarray(offset, np.float64).reshape(3)
        self.params = params or TilesetParams()
        self.geo_zero = None if geo_zero is None else tuple(float(v) for v in geo_zero)
        self.extras = dict(extras or {})
        self.meshes: dict[str, dict] = {}
        self.point_tiles: dict[str, dict] = {}
        self.pool: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}  # input tile -> (points, colours)
        self.skipped: list[str] = []

    @property
    def leaves(self) -> dict[str, dict]:
        return {**self.meshes, **self.point_tiles}

    def put(self, t: TileInput) -> str | None:
        """Write one mesh tile's content (replacing its previous version) or pool a point tile's points;
        returns 'mesh', 'points' or None (left out)."""
        spacing_from = t.points if t.points is not None and len(t.points) else t.vertices
        meta = {"tile": t.tile, **t.extras}
        if t.triangles is not None:
            try:
                data = glb_bytes(t.vertices, t.triangles, t.normals, self.geo_zero, t.tile,
                                 {**meta, "content": "mesh"}, t.colors)
            except DegenerateMesh as e:
                if t.points is None or not len(t.points):
                    self._skip(t.tile, f"degenerate mesh ({e}) and no points")
                    return None
                log.warning("3D Tiles: tile %s: degenerate mesh (%s): written as its points", t.tile, e)
            else:
                v, _, _ = read_glb(data)  # the box holds exactly what a client reads back
                uri = self.content.format(tile=t.tile)
                write_atomic(self.folder / uri, data)
                pad = self.params.box_pad_m
                self.pool.pop(t.tile, None)
                self.meshes[t.tile] = {
                    "_lo": v.min(axis=0) - pad, "_hi": v.max(axis=0) + pad,
                    "geometricError": point_spacing(spacing_from, self.params.min_spacing_m),
                    "content": {"uri": uri}, "extras": {"tile": t.tile, "content": "mesh"}}
                return "mesh"
        pts = t.points if t.triangles is not None else t.vertices
        pts = np.zeros((0, 3)) if pts is None else np.asarray(pts, np.float64).reshape(-1, 3)
        finite = np.isfinite(pts).all(axis=1)
        if not finite.any():
            self._skip(t.tile, "no finite point" if len(pts) else "no points")
            return None
        col = t.colors if t.triangles is None and t.colors is not None and len(t.colors) == len(pts) else None
        self._drop_mesh(t.tile)
        self.pool[t.tile] = (pts[finite], None if col is None else np.asarray(col, np.uint8).reshape(-1, 3)[finite])
        return "points"

    def _drop_mesh(self, tile: str) -> None:
        old = self.meshes.pop(tile, None)
        if old is not None:
            (self.folder / old["content"]["uri"]).unlink(missing_ok=True)

    def _skip(self, tile: str, why: str) -> None:
        self.skipped.append(tile)
        self._drop_mesh(tile)
        self.pool.pop(tile, None)
        log.warning("3D Tiles: tile %s left out: %s", tile, why)

    def transform(self) -> np.ndarray:
        if self.geo_zero is not None:
            return enu_to_ecef(self.geo_zero)
        m = np.eye(4)
        m[:3, 3] = self.offset
        return m

    # ------------------------------------------------------------ the level-of-detail tree
    def _point_tile(self, name: str, pts: np.ndarray, col: np.ndarray | None, level: int, kind: str) -> dict:
        origin = 0.5 * (pts.min(axis=0) + pts.max(axis=0))  # what glb_bytes takes by default, given to know it
        data = glb_bytes(pts, None, None, self.geo_zero, name,
                         {"tile": name, "content": "points", "points": len(pts), "level": level, "lod": kind}, col,
                         origin)
        # What a reader gets back (read_glb's arithmetic, without parsing the file again): the float32 offsets
        # plus the node translation, turned back from glTF's axes (exact: the matrix holds only 0 and ±1).
        written = ((pts - origin) @ ENU_TO_GLTF.T).astype(np.float32)
        v = (written.astype(np.float64) + ENU_TO_GLTF @ origin) @ ENU_TO_GLTF
        uri = self.content.format(tile=name)
        write_atomic(self.folder / uri, data)
        pad = self.params.box_pad_m
        node = {"_lo": v.min(axis=0) - pad, "_hi": v.max(axis=0) + pad,
                "geometricError": point_spacing(pts, self.params.min_spacing_m), "content": {"uri": uri},
                "extras": {"tile": name, "content": "points", "points": len(pts), "level": level, "lod": kind}}
        self.point_tiles[name] = node
        return node

    def _node(self, name: str, level: int, pts: np.ndarray, col: np.ndarray | None, meshes: list[dict]) -> dict:
        """The subtree of these points and mesh leaves (``_lo``/``_hi`` boxes; JSON fields added by write)."""
        par = self.params
        lo = np.min([*(m["_lo"] for m in meshes), *([pts.min(axis=0)] if len(pts) else [])], axis=0)
        hi = np.max([*(m["_hi"] for m in meshes), *([pts.max(axis=0)] if len(pts) else [])], axis=0)
        corner, width = _square(lo, hi)
        split_points = len(pts) > par.leaf_max_points
        can_split = width >= 2 * par.min_cell_m and level < 40
        if not can_split or (not split_points and len(meshes) <= par.max_children):
            if split_points:
                log.warning("3D Tiles: tile %s keeps %d points (> %d) in %.3f m: not split below %.3f m", name,
                            len(pts), par.leaf_max_points, width, par.min_cell_m)
            own, kids = (self._point_tile(name, pts, col, level, "all") if len(pts) else None), list(meshes)
        else:
            keep = np.zeros(len(pts), bool)
            if split_points:  # a subsample here, the rest to the quadrants
                keep[voxel_subsample(pts, par.lod_points, np.r_[corner, pts[:, 2].min()], width,
                                     par.leaf_min_points)] = True
            else:  # split only for the meshes: the points fit one tile, here
                keep[:] = True
            half = corner + 0.5 * width
            qp = (pts[:, 0] >= half[0]).astype(int) + 2 * (pts[:, 1] >= half[1])
            qm = [int(c[0] >= half[0]) + 2 * int(c[1] >= half[1])
                  for c in (0.5 * (m["_lo"] + m["_hi"]) for m in meshes)]
            groups = []
            for q in range(4):
                mine = ~keep & (qp == q)
                if mine.sum() < par.leaf_min_points:
                    keep |= mine  # too few for a tile of their own: they stay in the parent's content
                    mine[:] = False
                ms = [m for m, k in zip(meshes, qm) if k == q]
                groups.append((q, mine, ms))
            kids = []
            if not split_points and max(len(ms) for _, _, ms in groups) == len(meshes):
                kids = list(meshes)  # the meshes' centres do not part: splitting would only repeat this node
            else:
                for q, mine, ms in groups:
                    if mine.any() or ms:
                        kids.append(self._node(f"{name}{q}", level + 1, pts[mine],
                                               None if col is None else col[mine], ms))
            own = None
            if keep.any():
                own = self._point_tile(name, pts[keep], None if col is None else col[keep], level,
                                       "subsample" if split_points else "all")
        node = dict(own) if own is not None else {}
        boxes = [(own["_lo"], own["_hi"])] if own is not None else []
        boxes += [(k["_lo"], k["_hi"]) for k in kids]
        node["_lo"] = np.min([b[0] for b in boxes], axis=0)
        node["_hi"] = np.max([b[1] for b in boxes], axis=0)
        err = own["geometricError"] if own is not None else float(np.linalg.norm(node["_hi"] - node["_lo"]))
        node["geometricError"] = max([err, *(k["geometricError"] for k in kids)])
        if kids:
            node["refine"] = "ADD"
            node["children"] = kids
        return node

    def write(self) -> Path:
        """(Re)write the point tiles and ``tileset.json`` for the tiles put so far."""
        if not self.meshes and not self.pool:
            raise DegenerateMesh("no tile to write")
        old = {v["content"]["uri"] for v in self.point_tiles.values()}
        self.point_tiles = {}
        pooled = [self.pool[k] for k in sorted(self.pool)]
        pts = np.concatenate([p for p, _ in pooled]) if pooled else np.zeros((0, 3))
        col = np.concatenate([c for _, c in pooled]) if pooled and all(c is not None for _, c in pooled) else None
        meshes = [dict(v) for _, v in sorted(self.meshes.items())]
        root = self._node("p", 0, pts, col, meshes)
        if "content" not in root and len(root.get("children", [])) == 1:
            root = root["children"][0]  # a lone mesh: it is the root
        for uri in old - {v["content"]["uri"] for v in self.point_tiles.values()}:
            (self.folder / uri).unlink(missing_ok=True)  # a point tile of an earlier write, now gone
        root["refine"] = "ADD"
        root["transform"] = [float(x) for x in self.transform().T.ravel()]  # column-major
        diag = float(np.linalg.norm(root["_hi"] - root["_lo"]))
        root = _finish(root)
        doc = {"asset": {"version": "1.1", "generator": "aerotwin",
                         "extras": {"frame": "tile contents in local ENU (m); root transform ENU -> ECEF (WGS84)"
                                    if self.geo_zero else "tile contents in the input's own frame (not on a globe)",
                                    **({"geo_zero": {"lat_deg": self.geo_zero[0], "lon_deg": self.geo_zero[1],
                                                     "h_m": self.geo_zero[2]}} if self.geo_zero else {}),
                                    **self.extras}},
               "geometricError": max(diag, root["geometricError"]), "root": root}
        return write_atomic(self.folder / "tileset.json", json.dumps(doc, indent=1).encode())


def _finish(node: dict) -> dict:
    """The JSON of a node: its box from ``_lo``/``_hi`` (dropped), children finished, plain floats."""
    out = {"boundingVolume": {"box": _box(node["_lo"], node["_hi"])},
           "geometricError": float(node["geometricError"])}
    for k in ("refine", "transform", "content", "extras"):
        if k in node:
            out[k] = node[k]
    if node.get("children"):
        out["children"] = [_finish(k) for k in node["children"]]
    return json.loads(json.dumps(out, default=lambda a: a.tolist()))


def map_tiles(points: np.ndarray, meshes: list[dict]) -> list[TileInput]:
    """The twin as tiles: every mesh tile, plus the map points no mesh covers as one point set (the
    tileset cuts it into its level-of-detail tiles).

    ``meshes``: dicts with ``tile``, ``vertices``, ``triangles``, optional ``normals``, and ``bounds``
    [xmin, ymin, xmax, ymax] (recon's MeshTile fields). A point inside a mesh tile's bounds belongs to
    that mesh (the viewer hides those points under the mesh) and counts for its spacing; if that mesh
    degenerates, its points join the pool."""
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
    if free.any():
        out.append(TileInput("map points", pts[free]))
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
