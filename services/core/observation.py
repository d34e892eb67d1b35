"""Information gain (Eq. 1) and the Gall–Peters observation maps (Eqs. 2–7), docs/design.md §4.2–4.3.

For the points E_t of the map within C_range of the drone at x, with (dx, dy, dz) = p − x:

    u = atan2(dy, dx)                      (Eq. 2)     v = 2·dz / ‖p − x‖        (Eq. 3)
    i = ⌊(u + π) / (2π/n)⌋                 (Eq. 4)     j = ⌊(v + 2) / (4/m)⌋     (Eq. 5)

clamped to the n × m grid (u = π and v = 2 fall on the last row/column). The density map is
M_d(i, j) = |M(i, j)| / C_max clipped to [0, 1] (Eq. 6); the closeness map is the smallest
‖p − x‖ in the cell divided by C_range, and 1 for an empty cell (Eq. 7).

Derivation of C_max (:func:`c_max`). v = 2·sin φ, with φ the elevation, so dv = 2·cos φ dφ and the
solid angle dΩ = cos φ dφ du = du dv / 2: the Gall–Peters grid is equal-area, and each of its
n·m cells, (2π/n) × (4/m) in (u, v), sees the same solid angle Ω = 4π/(n·m). A LiDAR sees the first
surface along each ray, so the most a cell can be worth is one surface filling its whole solid
angle at the edge of the useful range, area Ω·C_range², covered as densely as the novelty filter
allows: points at least δ_ob apart pack at most as a hexagonal lattice, 2/(√3·δ_ob²) points per m².
Hence

    C_max = (4π / (n·m)) · C_range² · 2 / (√3 · δ_ob²).

Points seen from several positions (several surfaces inside one cone, or an oblique surface) can
exceed it, hence the clip to [0, 1].
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


def information_gain(points: np.ndarray, position: np.ndarray, a: float = 1.0, xi: float = 2.0,
                     delta_td: float = 10.0) -> np.ndarray:
    """R(p) = a · ξ^(−‖p − x‖ / δ_td) for each point (Eq. 1): (N,) float64."""
    d = np.linalg.norm(np.asarray(points, np.float64).reshape(-1, 3) - np.asarray(position, np.float64), axis=1)
    return a * np.power(float(xi), -d / float(delta_td))


def c_max(c_range: float, delta_ob: float, n: int, m: int) -> float:
    """The count at which a cell's density saturates (see the module docstring for the derivation)."""
    return (4.0 * math.pi / (n * m)) * c_range ** 2 * 2.0 / (math.sqrt(3.0) * delta_ob ** 2)


@nb.njit(cache=True)
def _project(P, count, pos, c_range, n, m, counts, closest):
    r2max = c_range * c_range
    du = 2.0 * math.pi / n
    dv = 4.0 / m
    for k in range(count):
        dx = np.float64(P[k, 0]) - pos[0]
        dy = np.float64(P[k, 1]) - pos[1]
        dz = np.float64(P[k, 2]) - pos[2]
        r2 = dx * dx + dy * dy + dz * dz
        if r2 > r2max:
            continue
        r = math.sqrt(r2)
        u = math.atan2(dy, dx)
        v = 2.0 * dz / r if r > 0.0 else 0.0
        i = int(math.floor((u + math.pi) / du))
        j = int(math.floor((v + 2.0) / dv))
        i = min(max(i, 0), n - 1)
        j = min(max(j, 0), m - 1)
        counts[i, j] += 1
        if r < closest[i, j]:
            closest[i, j] = r


def project(points: np.ndarray, position: np.ndarray, c_range: float, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 2–5 over E_t: (counts (n, m) int64, closest distance (n, m) float64, inf where empty)."""
    P = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    counts = np.zeros((n, m), np.int64)
    closest = np.full((n, m), np.inf)
    _project(P, P.shape[0], np.asarray(position, np.float64).reshape(3), float(c_range), int(n), int(m), counts, closest)
    return counts, closest


def density_map(points: np.ndarray, position: np.ndarray, n: int, m: int, c_range: float,
                delta_ob: float) -> np.ndarray:
    """M_d (Eq. 6): (n, m) float32 in [0, 1]."""
    counts, _ = project(points, position, c_range, n, m)
    return np.clip(counts / c_max(c_range, delta_ob, n, m), 0.0, 1.0).astype(np.float32)


def closeness_map(points: np.ndarray, position: np.ndarray, n: int, m: int, c_range: float) -> np.ndarray:
    """M_c (Eq. 7) divided by C_range: (n, m) float32 in [0, 1], 1 for an empty cell."""
    _, closest = project(points, position, c_range, n, m)
    return maps_from_projection(np.zeros((n, m), np.int64), closest, c_range, 1.0)[1]


def maps_from_projection(counts: np.ndarray, closest: np.ndarray, c_range: float,
                         cmax: float) -> tuple[np.ndarray, np.ndarray]:
    """(M_d, M_c) as float32 in [0, 1] from :func:`project`'s output: M_d = clip(counts / C_max, 0, 1),
    M_c = clip(closest / C_range, 0, 1), 1 where a cell is empty (one pass, numba)."""
    counts, closest = np.ascontiguousarray(counts), np.ascontiguousarray(closest, np.float64)
    density = np.empty(counts.shape, np.float32)
    closeness = np.empty(closest.shape, np.float32)
    _maps(counts.reshape(-1), closest.reshape(-1), float(c_range), float(cmax), density.reshape(-1),
          closeness.reshape(-1))
    return density, closeness


@nb.njit(cache=True)
def _maps(counts, closest, c_range, cmax, density, closeness):
    for k in range(counts.shape[0]):
        density[k] = min(max(counts[k] / cmax, 0.0), 1.0)
        r = closest[k]
        closeness[k] = min(max(r / c_range, 0.0), 1.0) if np.isfinite(r) else 1.0
