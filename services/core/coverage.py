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

import math
from dataclasses import dataclass

import numba as nb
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
    """The grid of one map (an episode's, or a fleet's). The grids are allocated once per episode and updated in
    place; the view is read from them directly (numba kernels below)."""

    def __init__(self, bounds, params: CoverageParams | None = None):
        self.params = params if params is not None else CoverageParams()
        b = np.asarray(bounds, np.float64).reshape(6)
        self.lo, self.hi = b[:3].copy(), b[3:].copy()
        c = self.params.cell
        self.shape = tuple(int(v) for v in np.maximum(1, np.ceil((self.hi - self.lo) / c - 1e-9)))  # (nx, ny, nz)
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

    def _cell3(self, position) -> tuple[int, int, int]:
        """:meth:`cell_of` of one position, as three ints (no arrays: the per-step path)."""
        x = np.asarray(position, np.float64).reshape(3)
        c, lo, sh = self.params.cell, self.lo, self.shape
        return (min(max(math.floor((x[0] - lo[0]) / c), 0), sh[0] - 1),
                min(max(math.floor((x[1] - lo[1]) / c), 0), sh[1] - 1),
                min(max(math.floor((x[2] - lo[2]) / c), 0), sh[2] - 1))

    def cell_of(self, xyz: np.ndarray) -> np.ndarray:
        """(…, 3) positions → (…, 3) int voxel indices, clamped to the grid."""
        q = np.floor((np.asarray(xyz, np.float64) - self.lo) / self.params.cell).astype(np.int64)
        return np.clip(q, 0, np.asarray(self.shape) - 1)

    def add(self, points: np.ndarray, origins: np.ndarray | None = None) -> None:
        """Count accepted points (N, 3) into the grid (exactly: every point once); with their sensor
        ``origins`` ((N, 3) or (3,)) also carve the free space their beams crossed. One pass over the points
        (numba): a step touches a few hundred cells of grids that are reused, never reallocated."""
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return
        if origins is not None:
            o = np.asarray(origins, np.float64)
            one = o.ndim == 1
            o = np.ascontiguousarray(o).reshape(-1, 3)
            if not one and len(o) != len(pts):
                raise ValueError(f"origins {o.shape} do not match points {pts.shape}")
            c = self.params.cell
            _carve(o, one, pts, self.lo, self.hi, c, c / 2, c / 4, self.free)
        _count(pts, self.lo, self.hi, self.params.cell, self.params.column_cell, self.voxels, self.counts, self.top,
               self.column_top)

    def visit(self, position: np.ndarray) -> None:
        i, j, k = self._cell3(position)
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

    def egocentric(self, position: np.ndarray) -> np.ndarray:
        """The (len(CHANNELS), size, size) uint8 view centred on ``position``'s column."""
        out = np.empty((len(CHANNELS), self.params.size, self.params.size), np.uint8)
        i0, j0, k0 = self._cell3(position)
        z = float(np.asarray(position, np.float64).reshape(3)[2])
        _view(self.counts, self.voxels, self.top, self.visited, i0, j0, k0, z, self.params.saturate,
              self._span, out)
        return out


@nb.njit(cache=True)
def _cell(v, lo, cell, n):
    """floor((v − lo) / cell) clamped to [0, n − 1] (``CoverageMap.cell_of``, one coordinate)."""
    q = int(math.floor((v - lo) / cell))
    return min(max(q, 0), n - 1)


@nb.njit(cache=True)
def _count(P, lo, hi, cell, fcell, voxels, counts, top, column_top):
    nx, ny, nz = voxels.shape
    fu, fv = column_top.shape
    for r in range(P.shape[0]):
        x, y, z = P[r, 0], P[r, 1], P[r, 2]
        i, j, k = _cell(x, lo[0], cell, nx), _cell(y, lo[1], cell, ny), _cell(z, lo[2], cell, nz)
        voxels[i, j, k] += 1
        counts[i, j] += 1
        if z > top[i, j]:
            top[i, j] = z
        if lo[0] <= x < hi[0] and lo[1] <= y < hi[1]:
            u = min(int(math.floor((x - lo[0]) / fcell)), fu - 1)  # float rounding at the upper edge
            v = min(int(math.floor((y - lo[1]) / fcell)), fv - 1)
            zf = np.float32(z)
            if zf > column_top[u, v]:
                column_top[u, v] = zf


@nb.njit(cache=True)
def _carve(O, one, P, lo, hi, cell, short, step, free):
    """Each beam origin → point, sampled every ``step`` from the origin up to ``short`` before its return: the
    samples inside the bounds mark their voxels free."""
    nx, ny, nz = free.shape
    for r in range(P.shape[0]):
        q = 0 if one else r
        ox, oy, oz = O[q, 0], O[q, 1], O[q, 2]
        dx, dy, dz = P[r, 0] - ox, P[r, 1] - oy, P[r, 2] - oz
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        reach = length - short
        inv = max(length, 1e-9)
        ux, uy, uz = dx / inv, dy / inv, dz / inv
        s = 0
        while s * step < reach:
            t = s * step
            x, y, z = ox + ux * t, oy + uy * t, oz + uz * t
            s += 1
            if lo[0] <= x < hi[0] and lo[1] <= y < hi[1] and lo[2] <= z < hi[2]:
                free[_cell(x, lo[0], cell, nx), _cell(y, lo[1], cell, ny), _cell(z, lo[2], cell, nz)] = True


@nb.njit(cache=True)
def _view(counts, voxels, top, visited, i0, j0, k0, z, sat, span, out):
    """The egocentric view (module docstring) straight from the grids: pixel (a, b) is column
    (i0 − size//2 + a, j0 − size//2 + b); outside the grid every channel is 0 but ``outside`` (255)."""
    nx, ny, nz = voxels.shape
    size = out.shape[1]
    klo, khi = max(0, k0 - 1), min(nz, k0 + 2)
    for a in range(size):
        i = i0 - size // 2 + a
        for b in range(size):
            j = j0 - size // 2 + b
            if i < 0 or i >= nx or j < 0 or j >= ny:
                out[0, a, b] = out[1, a, b] = out[2, a, b] = out[3, a, b] = 0
                out[4, a, b] = 255
                continue
            out[0, a, b] = min(255, (counts[i, j] * 255) // sat)
            hit = 0
            for k in range(klo, khi):
                if voxels[i, j, k] > 0:
                    hit = 255
            out[1, a, b] = hit
            t = top[i, j]
            if np.isfinite(t):
                out[2, a, b] = int(min(max(np.rint(128.0 + 127.0 * (t - z) / span), 1.0), 255.0))
            else:
                out[2, a, b] = 0
            out[3, a, b] = 255 if visited[i, j] else 0
            out[4, a, b] = 0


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
    for a in range(3):  # (x−xmin, xmax−x, y−ymin, ymax−y, z−zmin, zmax−z)
        for s, d in enumerate((float(x[a] - b[a]), float(b[a + 3] - x[a]))):
            out[n_actions + 2 * a + s] = 2.0 * min(max(d / c_range, 0.0), 1.0) - 1.0
    out[-1] = min(max(2.0 * steps / max(1, max_steps) - 1.0, -1.0), 1.0)
    return out
