"""The live reconstructor's state, without the bus: a tile store fed with map points, and a round
that rebuilds the due tiles into MeshTile-ready meshes. ``node.py`` only wires it to zenoh."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .tile_pipeline import DegenerateTile, PipelineParams, reconstruct
from .tile_grid import TileStore

log = logging.getLogger(__name__)

MAX_ABS_COORD = 1.0e6
"""m: a world point farther than this from the geographic zero is not in one local ENU frame."""


class BadPoints(ValueError):
    """Map points that decode but make no sense for this map (another geographic zero, absurd coordinates)."""


@dataclass
class BuiltTile:
    tile: str
    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    bounds: np.ndarray
    source_points: int
    version: int


class Reconstructor:
    """Thread-safe: ``add`` runs on the subscription's thread, ``rebuild_round`` on the timer's."""

    def __init__(self, params: PipelineParams, tile_size: float, tile_margin: float, min_new_points: int,
                 max_tiles_per_round: int, rng: np.random.Generator):
        self.params, self.min_new, self.max_tiles = params, int(min_new_points), int(max_tiles_per_round)
        self.store = TileStore(tile_size, tile_margin)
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

    def rebuild_round(self) -> list[BuiltTile]:
        """Rebuild at most ``max_tiles`` due tiles. Degenerate tiles are skipped with one log line each
        and counted; they wait for ``min_new`` more points before the next try."""
        with self._lock:
            due = self.store.due(self.min_new)[: self.max_tiles]
            work = [(t, *self.store.gather(t), self.store.bounds(t)) for t in due]
        out = []
        for tile, pts, org, bounds in work:
            try:
                res = reconstruct(pts, org, self.params, self.rng, bounds=bounds)
            except DegenerateTile as e:
                with self._lock:
                    self.store.mark_built(tile)
                self.degenerate += 1
                log.warning("tile %s skipped (%d points): degenerate: %s", tile, len(pts), e)
                continue
            with self._lock:
                version = self.store.mark_built(tile)
            self.built += 1
            m = res.mesh
            out.append(BuiltTile(tile, m.vertices, m.triangles, m.normals, bounds, len(pts), version))
            log.info("tile %s v%d: %d points → %d WLOP → %d triangles", tile, version, len(pts), len(res.points),
                     len(m.triangles))
        return out

    def export(self, built: BuiltTile, folder: str | Path, fleet: str) -> Path:
        """Write the tile as ``folder/<fleet>_<tile>.glb`` (for game engines) and keep ``folder/tileset.json``
        (3D Tiles 1.1, those same GLBs as content) current. A mesh that degenerates is one log line."""
        from aerotwin.formats.tiles3d import TileInput, Tileset

        if self._tileset is None or self._tileset.folder != Path(folder):
            self._tileset = Tileset(folder, self.geo_zero, extras={"fleet": fleet}, content=f"{fleet}_{{tile}}.glb")
        with self._lock:
            pts, _ = self.store.gather(built.tile)
        b = built.bounds
        own = pts[(pts[:, 0] >= b[0]) & (pts[:, 0] < b[2]) & (pts[:, 1] >= b[1]) & (pts[:, 1] < b[3])]
        self._tileset.put(TileInput(built.tile, built.vertices, built.triangles, built.normals, points=own,
                                    extras={"version": built.version, "bounds": [float(x) for x in b]}))
        if self._tileset.leaves:
            self._tileset.write()
        return Path(folder) / f"{fleet}_{built.tile}.glb"

    def figures(self) -> dict:
        return {"points": len(self.store), "tiles": len(self.store.tiles), "tiles_built": self.built,
                "tiles_degenerate": self.degenerate}
