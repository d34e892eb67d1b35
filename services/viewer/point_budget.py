"""The points a browser is shown: square tiles, a global point budget, per-tile decimation, incremental chunks.

Every accepted world point is kept here (server side) in the square tile ``ix_iy`` that holds it (the recon
tiles' naming, so a mesh tile can hide exactly its own points). Each point draws a rank in [0, 2^16) once,
from the passed generator; a tile at decimation level L shows the points with ``rank < 2^16 >> L`` (about
one in 2^L), so what a tile shows is a fixed function of its points and its level, whatever the arrival order.

New points go out as ONE new chunk (a point-cloud node) per tile they fall in, or, for live updates, as one
inbox node per update that :meth:`TileCloud.commit` later files into per-tile chunks (the browser then builds
one object per update, not one per tile touched). Within a tile, chunks merge log-structurally (FANOUT of one
tier become one of the next), so each point is re-sent O(log n) times and never the whole cloud. A tile is
rebuilt as one chunk (its old chunks removed) only for the budget: while more than ``budget`` points are shown,
the tile that shows the most goes one level coarser (dense tiles are thinned first; sparse ones keep every
point). Each of these touches one tile.

What the server holds is bounded too (issue 32): at most ``held_budget`` points, all tiles together. Past it the
tile holding the most keeps one level fewer of its points (``keep_level``: only ``rank < 2^16 >> keep_level``, the
same nested subsets the display levels show, so a tile always shows a subset of what is held), and new points
below a tile's kept level are not stored. Every point let go is counted (``points_evicted``); the full map stays
the processor's (``map/cloud`` on the bus), the viewer holds a level-of-detail copy of it.

The core is numpy in, plain operations out (:class:`PutChunk`, :class:`DropChunk`); the scene module turns
those into viser calls. No bus, no viser, no globals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

RANK_RANGE = 1 << 16

Colorize = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``colorize(points_world (N,3) float32, drone_index (N,) uint16) -> (N,3) uint8``."""


@dataclass
class PutChunk:
    """Show ``points`` (local: world minus ``origin``) as node ``chunk`` of tile ``tile`` (or of the inbox)."""

    tile: str
    chunk: str
    origin: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    precision: str = "float16"  # tile chunks span one tile: float16 is enough; inbox chunks span a scan
    level: int = 0  # the tile's decimation level: it shows about one point in 2^level (drawn 2^(level/2) larger)


INBOX = "inbox"
"""Pseudo tile of the fresh nodes: a message's new points go out at once as ONE node (what a bare viser script
would send), and are moved into their tiles' chunks by :meth:`TileCloud.commit` a few messages later, so the
browser builds one object per message instead of one per tile touched."""


@dataclass
class DropChunk:
    tile: str
    chunk: str


@dataclass
class _Chunk:
    name: str
    seg: int  # the chunk shows the tile's segments seg, seg+1, ... up to the next chunk's seg
    shown: int
    tier: int = 0  # 0: one message's points; k: the merge of FANOUT chunks of tier k-1


FANOUT = 4
"""Chunks of one tier that merge into one of the next (log-structured, tiered): each point is re-sent about
log_4(n) times and a tile holds at most 3 chunks per tier, while only every 3rd message causes a merge."""


@dataclass
class _Tile:
    key: str
    origin: np.ndarray
    segments: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)  # points, drones, ranks
    chunks: list[_Chunk] = field(default_factory=list)  # in segment order; together they cover every segment
    level: int = 0
    count: int = 0  # points held
    keep_level: int = 0  # held: the points with rank < RANK_RANGE >> keep_level; level >= keep_level

    @property
    def shown(self) -> int:
        return sum(c.shown for c in self.chunks)

    def threshold(self) -> int:
        return RANK_RANGE >> self.level

    def merge_from(self, seg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Merge segments seg.. into one (in place) and return it."""
        if len(self.segments) - seg > 1:
            tail = self.segments[seg:]
            self.segments[seg:] = [tuple(np.concatenate([s[i] for s in tail]) for i in range(3))]  # type: ignore
        return self.segments[seg]


def _free_name(prefix: str, used) -> str:
    """The lowest ``prefix{k}`` not in ``used``. Names are reused once their node is dropped: viser keeps the
    removal of every node name it was ever sent in its replay buffer, so a fresh name per chunk grew the viewer
    by ~0.5 kB a chunk for good (13.7 % in the 30-minute soak); a bounded set of names keeps it flat."""
    taken = set(used)
    k = 0
    while f"{prefix}{k}" in taken:
        k += 1
    return f"{prefix}{k}"


def tile_index(points: np.ndarray, tile_size: float) -> np.ndarray:
    """(N, 2) int64 tile indices of world points (x and y floored to the tile grid)."""
    return np.floor(np.asarray(points)[:, :2] / tile_size).astype(np.int64)


def tile_key(ix: int, iy: int) -> str:
    return f"{int(ix)}_{int(iy)}"


class TileCloud:
    """One fleet's points, tiled and decimated under a point budget. See the module docstring."""

    def __init__(self, tile_size: float, budget: int, chunks_per_tile: int, rng: np.random.Generator,
                 colorize: Colorize, held_budget: int = 0):
        if tile_size <= 0 or budget <= 0 or chunks_per_tile < 1:
            raise ValueError("tile_size and budget must be positive, chunks_per_tile at least 1")
        self.tile_size, self.budget, self.chunks_per_tile = float(tile_size), int(budget), int(chunks_per_tile)
        self.held_budget = max(0, int(held_budget))  # 0: every point is held
        self.held = 0  # points held, all tiles
        self.evicted = 0  # points let go under held_budget (never stored, or thinned out of a tile)
        self.rng, self.colorize = rng, colorize
        self.tiles: dict[str, _Tile] = {}
        self.received = 0
        self.shown = 0
        self.inbox: list[tuple[str, int]] = []  # fresh nodes not yet filed into tiles: (name, points shown)
        self._pending: dict[str, int] = {}  # tile -> its first segment that is still in the inbox
        self._lo = np.full(3, np.inf)  # bounding box of every point received
        self._hi = np.full(3, -np.inf)

    # ---------------------------------------------------------------- ingest
    def add(self, points: np.ndarray, drones: np.ndarray, *, fresh: bool = False,
            hidden: frozenset[str] | set[str] = frozenset()) -> list[PutChunk | DropChunk]:
        """Take new world points (N,3) with their drone indices (N,); return what the browser must change.
        ``fresh``: show them as one inbox node now (leaving out tiles in ``hidden``, the ones under a mesh) and
        file them into their tiles at the next :meth:`commit`; otherwise straight into tile chunks."""
        points = np.ascontiguousarray(points, dtype=np.float32)
        drones = np.ascontiguousarray(drones, dtype=np.uint16)
        if len(points) == 0:
            return []
        ops: list[PutChunk | DropChunk] = [] if fresh else self.commit()
        ranks = self.rng.integers(0, RANK_RANGE, size=len(points), dtype=np.uint32).astype(np.uint16)
        idx = tile_index(points, self.tile_size)
        order = np.lexsort((idx[:, 1], idx[:, 0]))
        idx, points, drones, ranks = idx[order], points[order], drones[order], ranks[order]
        starts = np.flatnonzero(np.r_[True, np.any(idx[1:] != idx[:-1], axis=1)])
        ends = np.r_[starts[1:], len(points)]
        self.received += len(points)
        self._lo = np.minimum(self._lo, points.min(axis=0))
        self._hi = np.maximum(self._hi, points.max(axis=0))
        if fresh:
            keep = np.zeros(len(points), dtype=bool)
            for s, e in zip(starts, ends):
                tile = self._tile(int(idx[s, 0]), int(idx[s, 1]))
                held = self._holds(tile, ranks[s:e])
                if held.any():
                    self._pending.setdefault(tile.key, len(tile.segments))
                    tile.segments.append((points[s:e][held], drones[s:e][held], ranks[s:e][held]))
                    tile.count += int(held.sum())
                    self.held += int(held.sum())
                if tile.key not in hidden:
                    keep[s:e] = ranks[s:e] < tile.threshold()
            return ops + self._put_inbox(points[keep], drones[keep])
        for s, e in zip(starts, ends):
            tile = self._tile(int(idx[s, 0]), int(idx[s, 1]))
            held = self._holds(tile, ranks[s:e])
            if held.any():
                ops += self._add_to_tile(tile, points[s:e][held], drones[s:e][held], ranks[s:e][held])
        ops += self._enforce_budget()
        ops += self._enforce_held()
        return ops

    def _holds(self, tile: "_Tile", ranks: np.ndarray) -> np.ndarray:
        """Which new points of a tile are stored (those at its kept level); the rest counted as evicted."""
        held = ranks < (RANK_RANGE >> tile.keep_level)
        self.evicted += int(len(held) - held.sum())
        return held

    def _enforce_held(self) -> list[PutChunk | DropChunk]:
        """While more than ``held_budget`` points are held, the tile holding the most keeps one level fewer (and
        shows no more than it keeps). Only between commits: no tile then has segments waiting in the inbox."""
        ops: list[PutChunk | DropChunk] = []
        while self.held_budget and self.held > self.held_budget and not self._pending:
            tile = max(self.tiles.values(), key=lambda t: t.count)
            if (RANK_RANGE >> tile.keep_level) <= 1:
                break
            tile.keep_level += 1
            tile.level = max(tile.level, tile.keep_level)
            pts, drn, rnk = tile.merge_from(0)
            keep = rnk < (RANK_RANGE >> tile.keep_level)
            tile.segments[0] = (pts[keep], drn[keep], rnk[keep])
            gone = int(len(keep) - keep.sum())
            tile.count -= gone
            self.held -= gone
            self.evicted += gone
            ops += self._rebuild(tile)
        return ops

    def novel(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which of these points this cloud does not hold yet, by exact float32 coordinates, each
        compared with its own tile's points only (a map point is unique: the novelty filter keeps them δ_ob
        apart). Repeats within ``points`` count once (the first is novel). Used while a map/cloud re-fetch may
        overlap what already arrived live, so that nothing is counted or shown twice."""
        points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        keep = np.ones(len(points), dtype=bool)
        if len(points) == 0:
            return keep
        rows = points.view(np.dtype((np.void, 12))).ravel()
        _, first = np.unique(rows, return_index=True)
        dup = np.ones(len(points), dtype=bool)
        dup[first] = False
        keep &= ~dup
        idx = tile_index(points, self.tile_size)
        order = np.lexsort((idx[:, 1], idx[:, 0]))
        sidx = idx[order]
        starts = np.flatnonzero(np.r_[True, np.any(sidx[1:] != sidx[:-1], axis=1)])
        for s, e in zip(starts, np.r_[starts[1:], len(order)]):
            tile = self.tiles.get(tile_key(sidx[s, 0], sidx[s, 1]))
            if tile is None or not tile.segments:
                continue
            here = order[s:e]
            held = np.concatenate([seg[0] for seg in tile.segments]).view(np.dtype((np.void, 12))).ravel()
            keep[here] &= ~np.isin(rows[here], held)
        return keep

    def _put_inbox(self, pts: np.ndarray, drn: np.ndarray) -> list[PutChunk]:
        name = _free_name("i", (n for n, _ in self.inbox))
        self.inbox.append((name, len(pts)))
        if len(pts) == 0:
            return []
        self.shown += len(pts)
        origin = np.floor(pts.min(axis=0).astype(np.float64))
        return [PutChunk(INBOX, name, origin, (pts - origin.astype(np.float32)).astype(np.float32),
                         self.colorize(pts, drn), precision="float32")]

    def commit(self) -> list[PutChunk | DropChunk]:
        """File the inbox's points into their tiles (a chunk per tile touched, then the usual merging and
        budget), and drop the inbox nodes, in one update."""
        if not self.inbox and not self._pending:
            return []
        ops: list[PutChunk | DropChunk] = [DropChunk(INBOX, name) for name, n in self.inbox if n > 0]
        self.shown -= sum(n for _, n in self.inbox)
        self.inbox = []
        for key, start in self._pending.items():
            tile = self.tiles[key]
            pts, drn, rnk = tile.merge_from(start)
            keep = rnk < tile.threshold()
            if keep.any() or not tile.chunks:  # otherwise the segment joins the last chunk's range
                ops.append(self._put(tile, start, pts[keep], drn[keep]))
            ops += self._settle(tile)
        self._pending = {}
        ops += self._enforce_budget()
        ops += self._enforce_held()
        return [op for op in ops if not (isinstance(op, PutChunk) and len(op.points) == 0)]

    def _tile(self, ix: int, iy: int) -> _Tile:
        key = tile_key(ix, iy)
        tile = self.tiles.get(key)
        if tile is None:
            tile = self.tiles[key] = _Tile(key, np.array([ix * self.tile_size, iy * self.tile_size, 0.0]))
        return tile

    def _add_to_tile(self, tile: _Tile, pts: np.ndarray, drn: np.ndarray, rnk: np.ndarray) -> list:
        tile.segments.append((pts, drn, rnk))
        tile.count += len(pts)
        self.held += len(pts)
        keep = rnk < tile.threshold()
        if not keep.any() and tile.chunks:
            return []  # nothing to show: the segment joins the last chunk's range (chunks cover up to the next)
        ops: list[PutChunk | DropChunk] = [self._put(tile, len(tile.segments) - 1, pts[keep], drn[keep])]
        ops += self._settle(tile)
        return [op for op in ops if not (isinstance(op, PutChunk) and len(op.points) == 0)]

    def _settle(self, tile: _Tile) -> list[PutChunk | DropChunk]:
        # Log-structured, tiered merging: FANOUT chunks of one tier at the tail merge into one of the next tier,
        # so a tile holds O(log n) chunks and each point is re-sent O(log n) times, never the whole cloud.
        ops: list[PutChunk | DropChunk] = []
        while True:
            tail = tile.chunks[-FANOUT:]
            if len(tail) == FANOUT and len({c.tier for c in tail}) == 1:
                ops += self._merge_tail(tile, FANOUT, tail[0].tier + 1)
            elif len(tile.chunks) > self.chunks_per_tile:
                ops += self._merge_tail(tile, 2, max(c.tier for c in tile.chunks[-2:]))
            else:
                return ops

    def _put(self, tile: _Tile, seg: int, pts: np.ndarray, drn: np.ndarray) -> PutChunk:
        name = _free_name("c", (c.name for c in tile.chunks))
        tile.chunks.append(_Chunk(name, seg, len(pts)))
        self.shown += len(pts)
        local = (pts - tile.origin.astype(np.float32)).astype(np.float32)
        return PutChunk(tile.key, name, tile.origin.copy(), local, self.colorize(pts, drn), level=tile.level)

    def _drop(self, tile: _Tile, chunks: list[_Chunk]) -> list[DropChunk]:
        for c in chunks:
            tile.chunks.remove(c)
            self.shown -= c.shown
        # an empty chunk was never sent (see _add_to_tile), so there is nothing to remove in the browser
        return [DropChunk(tile.key, c.name) for c in chunks if c.shown > 0]

    def _merge_tail(self, tile: _Tile, k: int, tier: int) -> list[PutChunk | DropChunk]:
        """Replace the last k chunks of a tile by one chunk (of the given tier) showing the same points."""
        tail = tile.chunks[-k:]
        ops: list[PutChunk | DropChunk] = list(self._drop(tile, tail))
        pts, drn, rnk = tile.merge_from(tail[0].seg)
        keep = rnk < tile.threshold()
        ops.append(self._put(tile, tail[0].seg, pts[keep], drn[keep]))
        tile.chunks[-1].tier = tier
        return ops

    def _rebuild(self, tile: _Tile) -> list[PutChunk | DropChunk]:
        """Replace a tile's chunks by one chunk of what its level shows."""
        top = max((c.tier for c in tile.chunks), default=0)
        ops: list[PutChunk | DropChunk] = list(self._drop(tile, list(tile.chunks)))
        pts, drn, rnk = tile.merge_from(0)
        keep = rnk < tile.threshold()
        ops.append(self._put(tile, 0, pts[keep], drn[keep]))
        tile.chunks[-1].tier = top + 1
        return [op for op in ops if not (isinstance(op, PutChunk) and len(op.points) == 0)]

    def _enforce_budget(self) -> list[PutChunk | DropChunk]:
        ops: list[PutChunk | DropChunk] = []
        while self.shown > self.budget:
            tile = max(self.tiles.values(), key=lambda t: t.shown)
            if tile.threshold() <= 1:  # cannot thin further (one point in 65536 shown)
                break
            tile.level += 1
            ops += self._rebuild(tile)
        return ops

    def drop_drone(self, drone: int) -> list[PutChunk | DropChunk]:
        """Forget every point of one drone (its map was reset: a training fleet's new episode). The inbox is
        filed first; each tile that held any of its points is rebuilt as one chunk of what remains, and a tile
        left empty returns to level 0 (the budget thins it again if it must)."""
        ops: list[PutChunk | DropChunk] = self.commit()
        for tile in self.tiles.values():
            if not tile.segments:
                continue
            pts, drn, rnk = tile.merge_from(0)
            keep = drn != drone
            if keep.all():
                continue
            tile.segments[0] = (pts[keep], drn[keep], rnk[keep])
            self.held -= tile.count - int(keep.sum())
            tile.count = int(keep.sum())
            if tile.count == 0:
                tile.level = tile.keep_level = 0
            ops += self._rebuild(tile)
        return ops

    # ---------------------------------------------------------------- whole-state views
    def recolor(self) -> list[PutChunk | DropChunk]:
        """Every tile again as one chunk (after the colouring changed): the one whole resend, on request."""
        ops: list[PutChunk | DropChunk] = self.commit()
        for tile in self.tiles.values():
            ops += self._rebuild(tile)
        return ops

    def points_of(self, key: str) -> np.ndarray:
        """All of a tile's points, in arrival order."""
        return self.tiles[key].merge_from(0)[0]

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) corners of every point received, or None before the first."""
        return (self._lo.copy(), self._hi.copy()) if self.received else None

    def stats(self) -> dict[str, int]:
        return {"points_received": self.received, "points_shown": self.shown, "points_held": self.held,
                "points_evicted": self.evicted, "tiles": len(self.tiles),
                "chunks": sum(1 for t in self.tiles.values() for c in t.chunks if c.shown > 0),
                "max_level": max((t.level for t in self.tiles.values()), default=0)}
