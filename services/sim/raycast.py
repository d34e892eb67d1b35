"""Ray casts against the city mesh: :class:`MeshRayCaster` (the sim's, a uniform grid walked in numba) and
:class:`RayCaster` (pybullet's ``rayTestBatch``, its oracle in the tests and its peer in ``bench/sim.py``).
The beam patterns and presets are ``aerotwin.core.lidar``.

Both answer the same question the same way: the hit fraction along each segment origin → end of the first
triangle it crosses, either face (Bullet's concave-mesh ray test hits back faces too), 1.0 exactly for a miss.

Why a caster of our own. A step of the gym env casts ~700 short rays (the paper LiDAR's 304, the rangers'
384); pybullet spends ~1 µs a ray on them (its command buffer and a Python tuple of five per result), more than
all the rest of the step. The city is one static mesh of a few hundred to a few thousand triangles, so a
uniform grid over it, built once, and a 3-D DDA walk (Amanatides & Woo 1987) with Möller–Trumbore triangle
tests (1997) find the same first hit in a fraction of that (``bench/sim.py``: ``scan_ms`` against ``raw_ms``).

pybullet's ``rayTestBatch`` takes at most 16,383 rays a batch: it silently returns nothing for a numpy batch
of exactly 16,384 (measured with pybullet 3.2.7), so :class:`RayCaster` casts in chunks.
"""

from __future__ import annotations

import gc
import math
from dataclasses import dataclass
from operator import itemgetter

import numba as nb
import numpy as np

MAX_RAYS_PER_BATCH = 16_383
_FRACTION = itemgetter(2)  # rayTestBatch result: (body, link, hit fraction, position, normal)
_EDGE = 1e-4
"""barycentric tolerance at a triangle's edges: Bullet's (its edge test is cp·N ≥ −1e-4·|N|², i.e. each barycentric
coordinate ≥ −1e-4), so a ray grazing a building's corner hits or misses it as pybullet's does."""
MAX_CELLS = 1 << 18
"""grid cells at most (a cell's start index is 4 bytes: ≤ 1 MB for the index), whatever the mesh's extent."""


@dataclass
class RayCaster:
    """Batched ray casts against one pybullet client (each sim has its own DIRECT client)."""

    client: int
    num_threads: int = 1

    def cast(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Hit fraction along each ray in [0, 1]; 1.0 (exactly) for a miss. origins/ends (N, 3)."""
        import pybullet as p

        n = len(ends)
        frac = np.empty(n)
        if origins.shape != ends.shape:  # one origin for every ray
            full = np.empty_like(ends)
            full[:] = origins
            origins = full
        # pybullet answers with a tuple of tuples per ray (~10 objects each), freed right after reading
        # the hit fraction; letting the cyclic GC scan them costs more than the cast for large batches.
        gc_was_on = gc.isenabled()
        gc.disable()
        try:
            for s in range(0, n, MAX_RAYS_PER_BATCH):
                e = min(n, s + MAX_RAYS_PER_BATCH)
                res = p.rayTestBatch(origins[s:e], ends[s:e], numThreads=self.num_threads, physicsClientId=self.client)
                if len(res) != e - s:  # pybullet's silent failure mode: never let it pass as "all misses"
                    raise RuntimeError(f"rayTestBatch returned {len(res)} results for {e - s} rays")
                frac[s:e] = np.fromiter(map(_FRACTION, res), float, e - s)  # a miss has fraction 1.0
                del res
        finally:
            if gc_was_on:
                gc.enable()
        return frac


class MeshRayCaster:
    """First hits on a static triangle mesh through a uniform grid (built once, numba walks it).

    ``vertices`` (V, 3), ``triangles`` (T, 3). The grid covers the mesh's bounding box with cubic cells of side
    ``cell`` (default: the side that gives about ``MAX_CELLS`` cells, at least 1 m); each cell lists every
    triangle whose bounding box meets it. A ray is clipped to the box, then walked cell by cell; it stops at
    the first cell whose far side lies beyond its nearest hit so far."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, cell: float | None = None):
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        t = np.asarray(triangles, np.int64).reshape(-1, 3)
        corners = v[t]  # (T, 3, 3)
        self.v0 = np.ascontiguousarray(corners[:, 0])
        self.e1 = np.ascontiguousarray(corners[:, 1] - corners[:, 0])
        self.e2 = np.ascontiguousarray(corners[:, 2] - corners[:, 0])
        lo, hi = (v.min(axis=0), v.max(axis=0)) if len(v) else (np.zeros(3), np.ones(3))
        pad = 1e-6 * max(1.0, float(np.max(hi - lo)))
        lo, hi = lo - pad, hi + pad
        ext = hi - lo
        if cell is None:
            cell = max(1.0, float(np.cbrt(np.prod(ext) / MAX_CELLS)))
        dims = np.maximum(1, np.ceil(ext / cell)).astype(np.int64)
        while int(np.prod(dims)) > MAX_CELLS:  # a flat mesh: its thin axis gave one cell, the others too many
            cell *= 1.25
            dims = np.maximum(1, np.ceil(ext / cell)).astype(np.int64)
        self.cell, self.lo, self.dims = float(cell), lo, dims
        self.hi = lo + dims * cell
        tlo, thi = corners.min(axis=1), corners.max(axis=1)
        a = np.clip(np.floor((tlo - lo) / cell).astype(np.int64), 0, dims - 1)
        b = np.clip(np.floor((thi - lo) / cell).astype(np.int64), 0, dims - 1)
        self.start, self.tris = _build_grid(a, b, dims)

    def cast(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Hit fraction along each ray in [0, 1]; 1.0 (exactly) for a miss. ``ends`` (N, 3); ``origins`` (N, 3)
        or one (3,) origin for every ray."""
        e = np.ascontiguousarray(ends, np.float64).reshape(-1, 3)
        o = np.ascontiguousarray(origins, np.float64)
        one = o.ndim == 1 or o.shape == (1, 3)
        o = o.reshape(-1, 3)
        if not one and len(o) != len(e):
            raise ValueError(f"origins {o.shape} and ends {e.shape} differ")
        out = np.empty(len(e))
        _cast(o, one, e, self.v0, self.e1, self.e2, self.lo, self.hi, self.cell, self.dims, self.start, self.tris,
              out)
        return out


@nb.njit(cache=True)
def _build_grid(a, b, dims):
    """CSR lists of the triangles per cell: start (cells + 1,) int32, tris (K,) int32."""
    ny, nz = dims[1], dims[2]
    counts = np.zeros(dims[0] * ny * nz + 1, np.int32)
    for t in range(a.shape[0]):
        for i in range(a[t, 0], b[t, 0] + 1):
            for j in range(a[t, 1], b[t, 1] + 1):
                for k in range(a[t, 2], b[t, 2] + 1):
                    counts[(i * ny + j) * nz + k + 1] += 1
    start = np.cumsum(counts).astype(np.int32)
    fill = start[:-1].copy()
    tris = np.empty(start[-1], np.int32)
    for t in range(a.shape[0]):
        for i in range(a[t, 0], b[t, 0] + 1):
            for j in range(a[t, 1], b[t, 1] + 1):
                for k in range(a[t, 2], b[t, 2] + 1):
                    c = (i * ny + j) * nz + k
                    tris[fill[c]] = t
                    fill[c] += 1
    return start, tris


@nb.njit(cache=True, inline="always")
def _triangle(ox, oy, oz, dx, dy, dz, v0, e1, e2, t):
    """Möller–Trumbore, either face: the segment parameter of the crossing (> 0), or 2.0 for none. A crossing
    within ``_EDGE`` (barycentric) outside an edge counts, as in Bullet's ``btTriangleRaycastCallback``."""
    ax, ay, az = e1[t, 0], e1[t, 1], e1[t, 2]
    bx, by, bz = e2[t, 0], e2[t, 1], e2[t, 2]
    px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
    det = ax * px + ay * py + az * pz
    if det == 0.0:
        return 2.0
    inv = 1.0 / det
    sx, sy, sz = ox - v0[t, 0], oy - v0[t, 1], oz - v0[t, 2]
    u = (sx * px + sy * py + sz * pz) * inv
    if u < -_EDGE or u > 1.0 + _EDGE:
        return 2.0
    qx, qy, qz = sy * az - sz * ay, sz * ax - sx * az, sx * ay - sy * ax
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < -_EDGE or u + v > 1.0 + _EDGE:
        return 2.0
    s = (bx * qx + by * qy + bz * qz) * inv
    return s if s > 0.0 else 2.0


@nb.njit(cache=True, inline="always")
def _axis(o, d, t0, lo, cell, n):
    """One axis of the walk: the first cell, its step, the t of the next cell boundary, t across a cell."""
    c = int(math.floor((o + d * t0 - lo) / cell))
    c = min(max(c, 0), n - 1)
    if d > 0.0:
        return c, 1, (lo + (c + 1) * cell - o) / d, cell / d
    if d < 0.0:
        return c, -1, (lo + c * cell - o) / d, -cell / d
    return c, 0, np.inf, np.inf


@nb.njit(cache=True, inline="always")
def _slab(o, d, lo, hi, t0, t1):
    """[t0, t1] clipped to one axis' slab of the grid's box (t0 > t1: the segment misses it)."""
    if d == 0.0:
        if o < lo or o > hi:
            return 2.0, t1
        return t0, t1
    ta, tb = (lo - o) / d, (hi - o) / d
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@nb.njit(cache=True)
def _cast(O, one, E, v0, e1, e2, lo, hi, cell, dims, start, tris, out):
    nx, ny, nz = dims[0], dims[1], dims[2]
    for r in range(E.shape[0]):
        q = 0 if one else r
        ox, oy, oz = O[q, 0], O[q, 1], O[q, 2]
        dx, dy, dz = E[r, 0] - ox, E[r, 1] - oy, E[r, 2] - oz
        t0, t1 = _slab(ox, dx, lo[0], hi[0], 0.0, 1.0)
        t0, t1 = _slab(oy, dy, lo[1], hi[1], t0, t1)
        t0, t1 = _slab(oz, dz, lo[2], hi[2], t0, t1)
        out[r] = 1.0
        if t0 > t1:
            continue
        i, si, ti, di = _axis(ox, dx, t0, lo[0], cell, nx)
        j, sj, tj, dj = _axis(oy, dy, t0, lo[1], cell, ny)
        k, sk, tk, dk = _axis(oz, dz, t0, lo[2], cell, nz)
        best = 1.0
        while True:
            c = (i * ny + j) * nz + k
            for s in range(start[c], start[c + 1]):
                h = _triangle(ox, oy, oz, dx, dy, dz, v0, e1, e2, tris[s])
                if h < best:
                    best = h
            t_exit = min(ti, tj, tk)
            if best <= t_exit or t_exit > t1:
                break
            if ti == t_exit:
                i += si
                ti += di
                if i < 0 or i >= nx:
                    break
            elif tj == t_exit:
                j += sj
                tj += dj
                if j < 0 or j >= ny:
                    break
            else:
                k += sk
                tk += dk
                if k < 0 or k >= nz:
                    break
        out[r] = best
