"""Fixed-size tiles of the map: which points belong where, and which tiles are due for a rebuild.

The world's x/y plane is cut into squares of ``size`` metres; tile ``'ix_iy'`` covers
[ix·size, (ix+1)·size) × [iy·size, (iy+1)·size) (all heights). A tile is due once ``min_new``
points have arrived in it since its last build. Its solve also takes the neighbours' points within
``margin`` of its edges, so the cropped meshes of adjacent tiles meet without a seam.

Memory (issue 32): with ``resident_points`` > 0 at most that many points stay in memory; past it the least recently
used tiles (added to or gathered) are written to ``spill_dir`` as one float32 (N, 6) ``.npy`` each and read back
when they are gathered again. A live map grows where the drones fly, so the tiles off their path go to disk and
the store's memory stays flat however large the map becomes. ``spilled`` / ``loaded`` count it.
"""

from __future__ import annotations

import shutil
import tempfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def tile_id(ix: int, iy: int) -> str:
    return f"{int(ix)}_{int(iy)}"


def parse_tile_id(tile: str) -> tuple[int, int]:
    ix, iy = str(tile).split("_")
    return int(ix), int(iy)


@dataclass
class _Tile:
    chunks: list = field(default_factory=list)   # [(points (N,3) f4, origins (N,3) f4)] in memory
    count: int = 0  # all its points, in memory and on disk
    new: int = 0
    version: int = 0
    spilled: Path | None = None  # its points written before the chunks, when it was evicted

    @property
    def resident(self) -> int:
        return sum(len(c[0]) for c in self.chunks)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self.spilled is not None:  # back from the disk, before what arrived since
            a = np.load(self.spilled)
            self.chunks.insert(0, (a[:, :3], a[:, 3:]))
            self.spilled.unlink(missing_ok=True)
            self.spilled = None
        if len(self.chunks) > 1:  # consolidate once, so repeated gathers stay cheap
            self.chunks = [(np.concatenate([c[0] for c in self.chunks]), np.concatenate([c[1] for c in self.chunks]))]
        if not self.chunks:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return self.chunks[0]


class TileStore:
    """The map's points with their sensor origins, grouped by tile; at most ``resident_points`` in memory (0: all),
    the rest in ``spill_dir`` (default: a temporary folder, removed by :meth:`close`)."""

    def __init__(self, size: float, margin: float = 0.0, resident_points: int = 0, spill_dir: str | Path | None = None):
        if size <= 0:
            raise ValueError("tile size must be positive")
        self.size, self.margin = float(size), float(margin)
        self.resident_points = max(0, int(resident_points))
        self._tiles: dict[tuple[int, int], _Tile] = {}
        self._lru: OrderedDict[tuple[int, int], None] = OrderedDict()  # tiles with points in memory, oldest first
        self.resident = 0  # points in memory
        self.spilled = 0  # tiles written to disk (evicted), so far
        self.loaded = 0  # tiles read back from disk, so far
        self._dir, self._own_dir = (Path(spill_dir), False) if spill_dir else (None, True)

    def _touch(self, key: tuple[int, int]) -> None:
        self._lru[key] = None
        self._lru.move_to_end(key)

    def _folder(self) -> Path:
        if self._dir is None:
            self._dir = Path(tempfile.mkdtemp(prefix="aerotwin-recon-tiles-"))
        self._dir.mkdir(parents=True, exist_ok=True)
        return self._dir

    def _load(self, key: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        t = self._tiles[key]
        was = t.resident
        if t.spilled is not None:
            self.loaded += 1
        p, o = t.arrays()
        self.resident += len(p) - was
        self._touch(key)
        return p, o

    def _evict(self, keep: tuple = ()) -> None:
        """Write the least recently used tiles to disk while more than ``resident_points`` are in memory."""
        if not self.resident_points:
            return
        for key in list(self._lru):
            if self.resident <= self.resident_points:
                return
            if key in keep:
                continue
            t = self._tiles[key]
            p, o = self._load(key)  # the whole tile: what is on disk already and what came since
            path = self._folder() / f"{tile_id(*key)}.npy"
            np.save(path, np.hstack([p, o]).astype(np.float32, copy=False))
            t.chunks, t.spilled = [], path
            self.resident -= len(p)
            del self._lru[key]
            self.spilled += 1

    def close(self) -> None:
        """Remove the spill folder when the store made it."""
        if self._own_dir and self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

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
            key = (int(k[0]), int(k[1]))
            t = self._tiles.setdefault(key, _Tile())
            t.chunks.append((pts[idx].copy(), org[idx].copy()))
            t.count += len(idx)
            t.new += len(idx)
            self.resident += len(idx)
            self._touch(key)
            touched.append(tile_id(*k))
        self._evict(keep=tuple(tuple(int(v) for v in k) for k in keys))
        return touched

    def clear(self) -> None:
        """Forget every point (the map was re-placed: it is filed again from the processor's); tiles keep their
        build counts, so each next mesh of a tile replaces the one published before."""
        for t in self._tiles.values():
            if t.spilled is not None:
                t.spilled.unlink(missing_ok=True)
            t.chunks, t.count, t.new, t.spilled = [], 0, 0, None
        self._lru.clear()
        self.resident = 0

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
                if (ix + dx, iy + dy) not in self._tiles:
                    continue
                p, o = self._load((ix + dx, iy + dy))
                if dx or dy:
                    m = (p[:, 0] >= b[0]) & (p[:, 0] < b[2]) & (p[:, 1] >= b[1]) & (p[:, 1] < b[3])
                    p, o = p[m], o[m]
                ps.append(p)
                os_.append(o)
        if not ps:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        out = np.concatenate(ps), np.concatenate(os_)  # copies: what is evicted below stays valid here
        self._evict(keep=((ix, iy),))
        return out

    def mark_built(self, tile: str) -> int:
        """The tile was rebuilt (or skipped as degenerate): reset its new-point count; returns its version."""
        t = self._tiles[parse_tile_id(tile)]
        t.new = 0
        t.version += 1
        return t.version

    def count(self, tile: str) -> int:
        t = self._tiles.get(parse_tile_id(tile))
        return 0 if t is None else t.count
