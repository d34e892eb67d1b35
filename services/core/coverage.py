"""A top-down coverage/occupancy grid of one map, updated exactly from the accepted points, and the
drone-centred view of it that an explorer policy sees (beyond the paper: its state is only the two
Gall–Peters maps and the position; docs/design.md §4.1).

    cov = CoverageMap(bounds)                 # (xmin, ymin, zmin, xmax, ymax, zmax)
    cov.add(accepted_points)                  # the points Algorithm 1 accepted this step
    cov.visit(position)
    img = cov.egocentric(position)            # (CHANNELS, size, size) uint8

Definitions (cell side ``cell`` in x, y and z; cell (i, j) covers x ∈ [xmin + i·cell, xmin + (i+1)·cell)
and the same in y; layer k covers z ∈ [zmin + k·cell, zmin + (k+1)·cell); points outside the bounds
are clamped to the border cells):

- ``counts[i, j]``: the number of accepted points in column (i, j), all heights;
- ``voxels[i, j, k]``: the number of accepted points in voxel (i, j, k);
- ``top[i, j]``: the highest accepted z in column (i, j) (−inf where none);
- ``visited[i, j]``: the drone's position has been in column (i, j);
- ``column_top[u, v]``: the highest accepted z in the fine column (u, v) of side ``column_cell`` (−inf
  where none; points outside the bounds' x–y rectangle are left out): the shield's obstacle memory
  (:meth:`aerotwin.core.safety.ActionShield.remembered_clear`);
- ``free[i, j, k]``: known free space — a beam from a sensor origin to an accepted point crossed voxel
  (i, j, k) at least ``cell/2`` short of its return (sampled every ``cell/4`` along the beam), or the
  drone has been in it; a voxel holding a point is never free (:meth:`known_free`).

The egocentric view is world-aligned (the drone flies world-axis moves and never yaws) and centred
on the drone's own cell: pixel (a, b) of the view shows column (i₀ + a − size//2, j₀ + b − size//2),
with (i₀, j₀) the drone's column; a is along +x, b along +y. Channels (:data:`CHANNELS`):

0. ``seen``      min(255, ⌊255 · counts / saturate⌋) — where the map already has points;
1. ``obstacle``  255 where a voxel of layers k₀−1..k₀+1 around the drone's layer k₀ holds a point
   (what a move at this altitude can hit), else 0;
2. ``height``    the column's highest point relative to the drone, 128 + round(127·(top − z)/span)
   clipped to [1, 255] (span = the bounds' height), 0 where the column has no point;
3. ``visited``   255 where the drone has been;
4. ``outside``   255 outside the bounds (the distance to the city's edge, seen as an image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHANNELS = ("seen", "obstacle", "height", "visited", "outside")


@dataclass(frozen=True)
class CoverageParams:
    """The grid's constants, each with its reason."""

    cell: float = 2.5
    """cell side, m: a little more than C_step (2 m), so one move changes the drone's cell at most once."""
    size: int = 48
    """view side, cells: 120 m, the whole default city from its centre; ≥ 36, the smallest image side
    Stable-Baselines3's CNN policy (and its env checker) accepts."""
    saturate: int = 32
    """points per column at which ``seen`` saturates: about one scan's returns on a nearby wall."""
    column_cell: float = 0.25
    """side of the fine columns of ``column_top``, m: the shield's obstacle memory treats a whole column as
    solid up to its highest point, so this is how far it may overstate an obstacle sideways; 0.25 m is close to
    the 0.2 m street poles it has to keep, and 480 × 480 columns (0.9 MB) for the default city."""


class CoverageMap:
    """The grid of one map (an episode's, or a fleet's); padded by half a view on every side so
    that the view is one array slice."""

    def __init__(self, bounds, params: CoverageParams | None = None):
        self.params = params if params is not None else CoverageParams()
        b = np.asarray(bounds, np.float64).reshape(6)
        self.lo, self.hi = b[:3].copy(), b[3:].copy()
        c = self.params.cell
        self.shape = tuple(int(v) for v in np.maximum(1, np.ceil((self.hi - self.lo) / c - 1e-9)))  # (nx, ny, nz)
        self.pad = self.params.size // 2 + 1
        fc = self.params.column_cell
        self.column_shape = tuple(int(v) for v in np.maximum(1, np.ceil((self.hi[:2] - self.lo[:2]) / fc - 1e-9)))
        self._span = max(float(self.hi[2] - self.lo[2]), 1e-9)
        self.reset()

    def reset(self) -> None:
        nx, ny, nz = self.shape
        self.counts = np.zeros((nx, ny), np.int64)
        self.voxels = np.zeros((nx, ny, nz), np.int32)
        self.top = np.full((nx, ny), -np.inf)
        self.visited = np.zeros((nx, ny), bool)
        self.free = np.zeros((nx, ny, nz), bool)
        self.column_top = np.full(self.column_shape, -np.inf, np.float32)
        p = self.pad
        self._outside = np.full((nx + 2 * p, ny + 2 * p), 255, np.uint8)
        self._outside[p:p + nx, p:p + ny] = 0

    def cell_of(self, xyz: np.ndarray) -> np.ndarray:
        """(…, 3) positions → (…, 3) int voxel indices, clamped to the grid."""
        q = np.floor((np.asarray(xyz, np.float64) - self.lo) / self.params.cell).astype(np.int64)
        return np.clip(q, 0, np.asarray(self.shape) - 1)

    def add(self, points: np.ndarray, origins: np.ndarray | None = None) -> None:
        """Count accepted points (N, 3) into the grid (exactly: every point once); with their sensor
        ``origins`` ((N, 3) or (3,)) also carve the free space their beams crossed."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return
        if origins is not None:
            self._carve(np.broadcast_to(np.asarray(origins, np.float64), pts.shape), pts)
        ijk = self.cell_of(pts)
        nx, ny, nz = self.shape
        flat = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
        self.voxels.reshape(-1)[:] += np.bincount(flat, minlength=nx * ny * nz).astype(np.int32)
        col = ijk[:, 0] * ny + ijk[:, 1]
        self.counts.reshape(-1)[:] += np.bincount(col, minlength=nx * ny)
        np.maximum.at(self.top.reshape(-1), col, pts[:, 2])
        inside = ((pts[:, :2] >= self.lo[:2]) & (pts[:, :2] < self.hi[:2])).all(axis=1)
        uv = np.floor((pts[inside, :2] - self.lo[:2]) / self.params.column_cell).astype(np.int64)
        uv = np.minimum(uv, np.asarray(self.column_shape) - 1)  # float rounding at the upper edge
        np.maximum.at(self.column_top.reshape(-1), uv[:, 0] * self.column_shape[1] + uv[:, 1],
                      pts[inside, 2].astype(np.float32))

    def _carve(self, origins: np.ndarray, pts: np.ndarray) -> None:
        c = self.params.cell
        d = pts - origins
        length = np.linalg.norm(d, axis=1)
        reach = length - c / 2  # stop half a cell short of the return
        step = c / 4
        k = int(np.ceil(max(float(reach.max()), 0.0) / step))
        if k <= 0:
            return
        t = np.arange(k) * step  # distances along each beam
        u = d / np.maximum(length, 1e-9)[:, None]
        ok = t[None, :] < reach[:, None]
        samples = origins[:, None, :] + u[:, None, :] * t[None, :, None]
        inside = ((samples >= self.lo) & (samples < self.hi)).all(axis=2) & ok
        ijk = self.cell_of(samples[inside])
        self.free[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True

    def visit(self, position: np.ndarray) -> None:
        i, j, k = self.cell_of(position)
        self.visited[i, j] = True
        self.free[i, j, k] = True

    def known_free(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Every voxel meeting the box [lo, hi] is known free space and holds no point (a box
        reaching outside the bounds is not)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if (lo < self.lo).any() or (hi > self.hi).any():
            return False
        a, b = self.cell_of(lo), self.cell_of(hi)
        sl = tuple(slice(a[d], b[d] + 1) for d in range(3))
        return bool(self.free[sl].all() and not self.voxels[sl].any())

    def _padded(self, a: np.ndarray, fill) -> np.ndarray:
        p = self.pad
        out = np.full((a.shape[0] + 2 * p, a.shape[1] + 2 * p), fill, a.dtype)
        out[p:-p, p:-p] = a
        return out

    def egocentric(self, position: np.ndarray) -> np.ndarray:
        """The (len(CHANNELS), size, size) uint8 view centred on ``position``'s column."""
        s, sat = self.params.size, self.params.saturate
        i0, j0, k0 = self.cell_of(position)
        z = float(np.asarray(position, np.float64).reshape(3)[2])
        nz = self.shape[2]
        seen = np.minimum(255, (self.counts * 255) // sat).astype(np.uint8)
        layers = self.voxels[:, :, max(0, k0 - 1):min(nz, k0 + 2)].sum(axis=2)
        obstacle = np.where(layers > 0, 255, 0).astype(np.uint8)
        has = np.isfinite(self.top)
        rel = np.where(has, self.top - z, 0.0)
        height = np.where(has, np.clip(np.rint(128.0 + 127.0 * rel / self._span), 1, 255), 0).astype(np.uint8)
        visited = np.where(self.visited, 255, 0).astype(np.uint8)
        a0, b0 = i0 + self.pad - s // 2, j0 + self.pad - s // 2
        out = np.empty((len(CHANNELS), s, s), np.uint8)
        for c, grid in enumerate((seen, obstacle, height, visited)):
            out[c] = self._padded(grid, 0)[a0:a0 + s, b0:b0 + s]
        out[4] = self._outside[a0:a0 + s, b0:b0 + s]
        return out


def state_tail(position, bounds, last_action: int | None, n_actions: int, steps: int, max_steps: int,
               c_range: float) -> np.ndarray:
    """The explorer state after position and collision flag: heading one-hot (n_actions; all −1 before
    the first move), the six distances to the bounds (x − xmin, xmax − x, y − ymin, …; min(1, d/C_range)
    scaled to [-1, 1]) and the elapsed fraction 2·steps/max_steps − 1. float32 (n_actions + 7,)."""
    out = np.full(n_actions + 7, -1.0, np.float32)
    if last_action is not None:
        out[int(last_action)] = 1.0
    b = np.asarray(bounds, np.float64).reshape(6)
    x = np.asarray(position, np.float64).reshape(3)
    d = np.stack([x - b[:3], b[3:] - x], axis=1).reshape(6)  # (x−xmin, xmax−x, y−ymin, ymax−y, z−zmin, zmax−z)
    out[n_actions:n_actions + 6] = 2.0 * np.clip(d / c_range, 0.0, 1.0) - 1.0
    out[-1] = np.clip(2.0 * steps / max(1, max_steps) - 1.0, -1.0, 1.0)
    return out
