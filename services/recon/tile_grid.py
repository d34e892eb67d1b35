"""Fixed-size tiles of the map: which points belong where, and which tiles are due for a rebuild.

The world's x/y plane is cut into squares of ``size`` metres; tile ``'ix_iy'`` covers
[ix·size, (ix+1)·size) × [iy·size, (iy+1)·size) (all heights). A tile is due once ``min_new``
points have arrived in it since its last build. Its solve also takes the neighbours' points within
``margin`` of its edges, so the cropped meshes of adjacent tiles meet without a seam.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def tile_id(ix: int, iy: int) -> str:
    return f"{int(ix)}_{int(iy)}"


def parse_tile_id(tile: str) -> tuple[int, int]:
    ix, iy = str(tile).split("_")
    return int(ix), int(iy)


@dataclass
class _Tile:
    chunks: list = field(default_factory=list)   # [(points (N,3) f4, origins (N,3) f4)]
    count: int = 0
    new: int = 0
    version: int = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.chunks) > 1:  # consolidate once, so repeated gathers stay cheap
            self.chunks = [(np.concatenate([c[0] for c in self.chunks]), np.concatenate([c[1] for c in self.chunks]))]
        if not self.chunks:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return self.chunks[0]


class TileStore:
    """The map's points with their sensor origins, grouped by tile."""

    def __init__(self, size: float, margin: float = 0.0):
        if size <= 0:
            raise ValueError("tile size must be positive")
        self.size, self.margin = float(size), float(margin)
        self._tiles: dict[tuple[int, int], _Tile] = {}

    def __len__(self) -> int:
        return sum(t.count for t in self._tiles.values())

    @property
    def tiles(self) -> list[str]:
        return [tile_id(*k) for k in sorted(self._tiles)]

    def bounds(self, tile: str) -> np.ndarray:
        """[xmin, ymin, xmax, ymax] of a tile."""
        ix, iy = parse_tile_id(tile)
        return np.array([ix, iy, ix + 1, iy + 1], dtype=np.float64) * self.size

    def add(self, points: np.ndarray, origins: np.ndarray) -> list[str]:
        """File points (N,3) with their origins (N,3); returns the tiles that received any."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        org = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
        if len(pts) == 0:
            return []
        ij = np.floor(pts[:, :2].astype(np.float64) / self.size).astype(np.int64)
        keys, inv = np.unique(ij, axis=0, return_inverse=True)
        order = np.argsort(inv.ravel(), kind="stable")
        splits = np.cumsum(np.bincount(inv.ravel(), minlength=len(keys)))[:-1]
        touched = []
        for k, idx in zip(keys, np.split(order, splits)):
            t = self._tiles.setdefault((int(k[0]), int(k[1])), _Tile())
            t.chunks.append((pts[idx].copy(), org[idx].copy()))
            t.count += len(idx)
            t.new += len(idx)
            touched.append(tile_id(*k))
        return touched

    def clear(self) -> None:
        """Forget every point (the map was re-placed: it is filed again from the processor's); tiles keep their
        build counts, so each next mesh of a tile replaces the one published before."""
        for t in self._tiles.values():
            t.chunks, t.count, t.new = [], 0, 0

    def due(self, min_new: int) -> list[str]:
        """Tiles with at least ``min_new`` points since their last build, most new first."""
        ready = [(t.new, k) for k, t in self._tiles.items() if t.new >= max(1, int(min_new))]
        return [tile_id(*k) for _, k in sorted(ready, key=lambda x: (-x[0], x[1]))]

    def gather(self, tile: str) -> tuple[np.ndarray, np.ndarray]:
        """The tile's points and origins plus its neighbours' within ``margin`` of its edges."""
        ix, iy = parse_tile_id(tile)
        b = self.bounds(tile) + np.array([-1, -1, 1, 1]) * self.margin
        ps, os_ = [], []
        reach = int(np.ceil(self.margin / self.size)) if self.margin > 0 else 0
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                t = self._tiles.get((ix + dx, iy + dy))
                if t is None:
                    continue
                p, o = t.arrays()
                if dx or dy:
                    m = (p[:, 0] >= b[0]) & (p[:, 0] < b[2]) & (p[:, 1] >= b[1]) & (p[:, 1] < b[3])
                    p, o = p[m], o[m]
                ps.append(p)
                os_.append(o)
        if not ps:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return np.concatenate(ps), np.concatenate(os_)

    def mark_built(self, tile: str) -> int:
        """The tile was rebuilt (or skipped as degenerate): reset its new-point count; returns its version."""
        t = self._tiles[parse_tile_id(tile)]
        t.new = 0
        t.version += 1
        return t.version

    def count(self, tile: str) -> int:
        t = self._tiles.get(parse_tile_id(tile))
        return 0 if t is None else t.count
