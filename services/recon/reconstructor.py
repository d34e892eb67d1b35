"""The live reconstructor's state, without the bus: a tile store fed with map points, and a round
that rebuilds the due tiles into MeshTile-ready meshes. ``node.py`` only wires it to zenoh.

:func:`build_tile` is the one tile loop body: the file mode (``__main__.convert``) and the live rounds both use it.

Memory (issue 32), every bound a :class:`~.config.ReconConfig` option: the store keeps at most ``resident_points``
points in memory (the least recently used tiles go to ``spill_dir``, ``tile_grid.py``); each tile's newest mesh,
which late joiners are answered with, is kept on disk as its encoded payload (:class:`MeshShelf`), never in memory;
after each round the heap the pipeline freed goes back to the OS (glibc keeps it otherwise, so the RSS followed the
largest tile ever solved)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import shutil
import tempfile
import threading
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .poisson import Mesh
from .tile_grid import TileStore
from .tile_pipeline import DegenerateTile, PipelineParams, reconstruct

log = logging.getLogger(__name__)

MAX_ABS_COORD = 1.0e6
"""m: a world point farther than this from the geographic zero is not in one local ENU frame."""

try:
    _TRIM = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
except (OSError, AttributeError):  # not glibc
    _TRIM = None


def release_memory() -> None:
    """Give the heap freed since (a solve's neighbour lists, Open3D's octree) back to the OS."""
    if _TRIM is not None:
        _TRIM(0)


class BadPoints(ValueError):
    """Map points that decode but make no sense for this map (another geographic zero, absurd coordinates)."""


def own_points(points: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """The points inside a tile's [xmin, ymin, xmax, ymax] (a gather also holds its neighbours' margins)."""
    b = bounds
    return points[(points[:, 0] >= b[0]) & (points[:, 0] < b[2]) & (points[:, 1] >= b[1]) & (points[:, 1] < b[3])]


@dataclass
class TileBuild:
    """One tile through the pipeline: its mesh, or None with ``why`` when the tile is degenerate."""

    tile: str
    bounds: np.ndarray
    n_points: int  # points of the solve (the tile's and its margins')
    own: np.ndarray  # the tile's own points
    mesh: Mesh | None
    wlop_points: int = 0
    why: str = ""


def build_tile(store: TileStore, tile: str, params: PipelineParams, rng: np.random.Generator,
               lock=None) -> TileBuild:
    """Gather a tile with its margins (under ``lock``), reconstruct it cropped to its bounds."""
    with lock or nullcontext():
        pts, org = store.gather(tile)
    bounds = store.bounds(tile)
    try:
        res = reconstruct(pts, org, params, rng, bounds=bounds)
    except DegenerateTile as e:
        return TileBuild(tile, bounds, len(pts), own_points(pts, bounds), None, why=str(e))
    return TileBuild(tile, bounds, len(pts), own_points(pts, bounds), res.mesh, len(res.points))


@dataclass
class BuiltTile:
    tile: str
    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    bounds: np.ndarray
    source_points: int
    version: int
    own: np.ndarray  # the tile's own points (for a 3D Tiles export)


class MeshShelf:
    """Each tile's newest mesh as its encoded payload in a folder (``folder`` or a temporary one): what recon answers
    late joiners with, read back one reply at a time. Memory holds the keys only, however many tiles the map has."""

    class _Payload:
        """A stored reply: ``encode()`` reads it (what ``Node.queryable`` sends)."""

        def __init__(self, path: Path):
            self.path = path

        def encode(self) -> bytes:
            return self.path.read_bytes()

    def __init__(self, folder: str | Path | None = None):
        self._dir = Path(folder) if folder else Path(tempfile.mkdtemp(prefix="aerotwin-recon-meshes-"))
        self._own = not folder
        self._dir.mkdir(parents=True, exist_ok=True)
        self._paths: dict[str, Path] = {}
        self._lock = threading.Lock()

    def put(self, key: str, payload: bytes) -> None:
        path = self._dir / (key.replace("/", "~") + ".mesh")
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(payload)
        with self._lock:
            tmp.replace(path)  # a reply being read keeps the file it opened
            self._paths[key] = path

    def keys(self) -> list[str]:
        with self._lock:
            return list(self._paths)

    def get(self, key: str) -> "MeshShelf._Payload":
        with self._lock:
            return MeshShelf._Payload(self._paths[key])

    def close(self) -> None:
        if self._own:
            shutil.rmtree(self._dir, ignore_errors=True)


class Reconstructor:
    """Thread-safe: ``add`` runs on the subscription's thread, ``rebuild_round`` on the timer's."""

    def __init__(self, params: PipelineParams, tile_size: float, tile_margin: float, min_new_points: int,
                 max_tiles_per_round: int, rng: np.random.Generator, resident_points: int = 0,
                 spill_dir: str | Path | None = None):
        self.params, self.min_new, self.max_tiles = params, int(min_new_points), int(max_tiles_per_round)
        self.store = TileStore(tile_size, tile_margin, resident_points, Path(spill_dir) / "tiles" if spill_dir
                               else None)
        self.rng = rng
        self.geo_zero: tuple | None = None
        self.built = 0
        self.degenerate = 0
        self._tileset = None  # the export folder's 3D Tiles, once export() is used
        self._lock = threading.Lock()

    def add(self, points: np.ndarray, origins: np.ndarray, geo_zero: tuple) -> int:
        """File accepted map points; raises BadPoints (nothing is filed then)."""
        if len(points) == 0:
            return 0
        if np.abs(points).max() > MAX_ABS_COORD or np.abs(origins).max() > MAX_ABS_COORD:
            raise BadPoints(f"coordinates beyond {MAX_ABS_COORD:.0e} m of the geographic zero")
        gz = tuple(float(v) for v in geo_zero)
        with self._lock:
            if self.geo_zero is None:
                self.geo_zero = gz
            elif not np.allclose(gz, self.geo_zero, rtol=0, atol=1e-9):
                raise BadPoints(f"geographic zero {gz} differs from this map's {self.geo_zero}")
            self.store.add(points, origins)
        return len(points)

    def clear(self) -> None:
        """Forget every point filed (a trajectory correction moved them; see ``node.py``)."""
        with self._lock:
            self.store.clear()

    def close(self) -> None:
        with self._lock:
            self.store.close()

    def rebuild_round(self) -> list[BuiltTile]:
        """Rebuild at most ``max_tiles`` due tiles. Degenerate tiles are skipped with one log line each
        and counted; they wait for ``min_new`` more points before the next try."""
        with self._lock:
            due = self.store.due(self.min_new)[: self.max_tiles]
        out = []
        for tile in due:
            b = build_tile(self.store, tile, self.params, self.rng, self._lock)
            with self._lock:
                version = self.store.mark_built(tile)
            if b.mesh is None:
                self.degenerate += 1
                log.warning("tile %s skipped (%d points): degenerate: %s", tile, b.n_points, b.why)
                continue
            self.built += 1
            m = b.mesh
            out.append(BuiltTile(tile, m.vertices, m.triangles, m.normals, b.bounds, b.n_points, version, b.own))
            log.info("tile %s v%d: %d points → %d WLOP → %d triangles", tile, version, b.n_points, b.wlop_points,
                     len(m.triangles))
        if due:
            release_memory()
        return out

    def export(self, built: BuiltTile, folder: str | Path, fleet: str) -> Path:
        """Write the tile as ``folder/<fleet>_<tile>.glb`` (for game engines) and keep ``folder/tileset.json``
        (3D Tiles 1.1, those same GLBs as content) current. A mesh that degenerates is one log line."""
        from aerotwin.formats.tiles3d import TileInput, Tileset

        if self._tileset is None or self._tileset.folder != Path(folder):
            self._tileset = Tileset(folder, self.geo_zero, extras={"fleet": fleet}, content=f"{fleet}_{{tile}}.glb")
        b = built.bounds
        self._tileset.put(TileInput(built.tile, built.vertices, built.triangles, built.normals, points=built.own,
                                    extras={"version": built.version, "bounds": [float(x) for x in b]}))
        if self._tileset.leaves:
            self._tileset.write()
        return Path(folder) / f"{fleet}_{built.tile}.glb"

    def figures(self) -> dict:
        s = self.store
        with self._lock:  # one moment's figures (add() runs on the subscription's thread)
            return {"points": len(s), "tiles": len(s.tiles), "tiles_built": self.built,
                    "tiles_degenerate": self.degenerate,
                    "points_resident": s.resident, "tiles_spilled": s.spilled, "tiles_loaded": s.loaded}
