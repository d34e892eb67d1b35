"""Weighted locally optimal projection (WLOP), Huang et al. 2009, after Lipman et al. 2007 (LOP).

A random subset X of the input P is iterated toward the data; each step (Huang et al., Eq. 4):

    x_i ← Σ_j p_j (α_ij / v_j) / Σ_j (α_ij / v_j)                                  attraction to the data
        + μ · Σ_i' (x_i − x_i') (w_i' β_ii') / Σ_i' (w_i' β_ii')                   repulsion among X

    v_j = 1 + Σ_j' θ(‖p_j − p_j'‖)   input density: dense regions of P attract less (optional)
    w_i = 1 + Σ_i' θ(‖x_i − x_i'‖)   output density (i' = i included, as in CGAL): dense regions repel more

over the neighbours within the support radius h. Two kernels:

* ``kernel="cgal"`` (default) — CGAL's ``wlop_simplify_and_regularize_point_set`` exactly (CGAL 6.0.1,
  ``compute_update_sample_point``): θ(r) = exp(−4r²/h²), α = θ(r) (an L2 local mean), β = θ(r)/r²,
  repulsion only where at least 3 samples (itself included) lie within h, v_j only with
  ``uniform=True`` (CGAL's ``require_uniform_sampling``, default off), μ = 0.45. Started from CGAL's
  own initial subset, ours returns CGAL's output to 1e-9 m (tests/test_recon_core.py).
* ``kernel="huang"`` — the paper's: θ(r) = exp(−r²/(h/4)²), α = θ(r)/r (LOP's L1 median),
  β = θ(r)·|η'(r)|/r with η(r) = −r, i.e. θ(r)/r, v_j on by default, no 3-neighbour rule.

CGAL's kernel is the default, measured, not by taste: the L1 median's 1/r weight is singular at the
data, so each x_i stays with the returns nearest to it, and the repulsion's out-of-surface component
is never pulled back (on a 20 m × 20 m plane with 0.1 m noise, h = 1 m, μ = 0.45, 20 iterations, the
paper's kernel raised the mean out-of-plane distance from 0.080 m to 0.118 m; the L2 kernel brought it
to ~0.01 m). v_j is off by default as in CGAL: on bench/recon.py's SBAS tile it raised the mean
distance to the truth from 0.3945 m to 0.401 m (CGAL's initial subset, 20 iterations).

``wlop`` runs on a uniform grid of cells of side ≥ h (the data sorted by cell once, the samples
re-binned each iteration by a counting sort), so each sample's neighbours lie in its 3 × 3 × 3 cells;
each iteration is two numba passes parallel over the samples (w, then the update), each sample
writing only its own result. ``wlop_numpy`` is the same iteration with scipy k-d tree neighbour lists
and ``np.bincount`` sums, the oracle it is tested against.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

MU_CGAL = 0.45  # CGAL's fixed repulsion weight
_EPS2 = 1e-10  # squared distance below which a neighbour is the point itself (CGAL's threshold), m²
_EPS2_V = 1e-8  # the same for the input densities v_j (CGAL's)
_WSUM_MIN = 1e-10  # a weight sum below this leaves the term out (CGAL's)
_MAX_CELLS_PER_POINT = 4  # the grid never has more cells than this many per input point (or 2^15)


def _params(kernel: str, radius: float, uniform: bool | None) -> tuple[float, bool, int, bool]:
    """(s with θ = exp(−s r²), L1?, minimum neighbour count for repulsion, v_j on?)."""
    if kernel == "cgal":
        return 4.0 / (radius * radius), False, 3, bool(uniform) if uniform is not None else False
    if kernel == "huang":
        return 16.0 / (radius * radius), True, 0, bool(uniform) if uniform is not None else True
    raise ValueError(f"kernel {kernel!r}: 'cgal' or 'huang'")


# ---------------------------------------------------------------------------------------------- grid
def _grid_shape(p: np.ndarray, h: float) -> tuple[np.ndarray, float, np.ndarray]:
    """(lower corner, cell side ≥ h, cells per axis) of a grid over the data's bounding box."""
    lo = p.min(axis=0)
    ext = np.maximum(p.max(axis=0) - lo, 0.0)
    cap = max(1 << 15, _MAX_CELLS_PER_POINT * len(p))
    cell = h
    while True:
        dims = (ext // cell).astype(np.int64) + 1
        if int(np.prod(dims.astype(np.float64))) <= cap:
            return lo, cell, dims
        cell *= 1.25  # still ≥ h: every neighbour within h lies in the 3 × 3 × 3 cells


@nb.njit(cache=True, inline="always")
def _cell_of(x0, x1, x2, lo, inv, nx, ny, nz):
    """(cx, cy, cz) of a position, clamped to the grid (a point outside sees the border cells)."""
    cx = min(max(np.int64(math.floor((x0 - lo[0]) * inv)), 0), nx - 1)
    cy = min(max(np.int64(math.floor((x1 - lo[1]) * inv)), 0), ny - 1)
    cz = min(max(np.int64(math.floor((x2 - lo[2]) * inv)), 0), nz - 1)
    return cx, cy, cz


@nb.njit(cache=True)
def _bin(x, lo, inv, dims):
    """Counting sort of the points by cell: (start (cells + 1,), order): the points of cell c are
    order[start[c]:start[c + 1]]."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    n = x.shape[0]
    cell = np.empty(n, np.int64)
    start = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(n):
        cx, cy, cz = _cell_of(x[i, 0], x[i, 1], x[i, 2], lo, inv, nx, ny, nz)
        c = (cx * ny + cy) * nz + cz
        cell[i] = c
        start[c + 1] += 1
    for c in range(nx * ny * nz):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return start, order


@nb.njit(cache=True, parallel=True)
def _input_density(ps, start, lo, inv, dims, h2, s):
    """1/v_j for the (cell-sorted) data."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    n = ps.shape[0]
    out = np.empty(n)
    for j in nb.prange(n):
        cx, cy, cz = _cell_of(ps[j, 0], ps[j, 1], ps[j, 2], lo, inv, nx, ny, nz)
        v = 1.0
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                base = (ax * ny + ay) * nz
                for k in range(start[base + max(cz - 1, 0)], start[base + min(cz + 1, nz - 1) + 1]):
                    e0 = ps[k, 0] - ps[j, 0]
                    e1 = ps[k, 1] - ps[j, 1]
                    e2 = ps[k, 2] - ps[j, 2]
                    d2 = e0 * e0 + e1 * e1 + e2 * e2
                    if d2 <= h2 and d2 >= _EPS2_V:
                        v += math.exp(-s * d2)
        out[j] = 1.0 / v
    return out


@nb.njit(cache=True, parallel=True)
def _iterate(x, ps, inv_v, pstart, lo, inv, dims, h2, s, mu, l1, min_count, iterations):
    """``iterations`` WLOP steps from x (M, 3); ps, inv_v, pstart: the data sorted by cell."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    m = x.shape[0]
    xs = np.empty((m, 3))
    w = np.empty(m)
    for _ in range(iterations):
        xstart, order = _bin(x, lo, inv, dims)
        for k in range(m):
            xs[k, 0] = x[order[k], 0]
            xs[k, 1] = x[order[k], 1]
            xs[k, 2] = x[order[k], 2]
        # output densities w (of the cell-sorted samples)
        for i in nb.prange(m):
            cx, cy, cz = _cell_of(xs[i, 0], xs[i, 1], xs[i, 2], lo, inv, nx, ny, nz)
            acc = 1.0
            for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
                for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                    base = (ax * ny + ay) * nz
                    for k in range(xstart[base + max(cz - 1, 0)], xstart[base + min(cz + 1, nz - 1) + 1]):
                        e0 = xs[k, 0] - xs[i, 0]
                        e1 = xs[k, 1] - xs[i, 1]
                        e2 = xs[k, 2] - xs[i, 2]
                        d2 = e0 * e0 + e1 * e1 + e2 * e2
                        if d2 <= h2:  # itself included, as in CGAL
                            acc += math.exp(-s * d2)
            w[i] = acc
        # the update: attraction to the data, repulsion among the samples
        for i in nb.prange(m):
            q0 = xs[i, 0]
            q1 = xs[i, 1]
            q2 = xs[i, 2]
            cx, cy, cz = _cell_of(q0, q1, q2, lo, inv, nx, ny, nz)
            den = 0.0
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
                for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                    base = (ax * ny + ay) * nz
                    for k in range(pstart[base + max(cz - 1, 0)], pstart[base + min(cz + 1, nz - 1) + 1]):
                        e0 = ps[k, 0] - q0
                        e1 = ps[k, 1] - q1
                        e2 = ps[k, 2] - q2
                        d2 = e0 * e0 + e1 * e1 + e2 * e2
                        if d2 <= h2 and d2 >= _EPS2:
                            wt = math.exp(-s * d2) * inv_v[k]
                            if l1:
                                wt /= math.sqrt(d2)
                            den += wt
                            a0 += wt * ps[k, 0]
                            a1 += wt * ps[k, 1]
                            a2 += wt * ps[k, 2]
            if den >= _WSUM_MIN:
                n0 = a0 / den
                n1 = a1 / den
                n2 = a2 / den
            else:
                n0 = q0
                n1 = q1
                n2 = q2
            if mu > 0.0:
                rden = 0.0
                r0 = 0.0
                r1 = 0.0
                r2 = 0.0
                count = 0
                for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
                    for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                        base = (ax * ny + ay) * nz
                        for k in range(xstart[base + max(cz - 1, 0)], xstart[base + min(cz + 1, nz - 1) + 1]):
                            e0 = q0 - xs[k, 0]
                            e1 = q1 - xs[k, 1]
                            e2 = q2 - xs[k, 2]
                            d2 = e0 * e0 + e1 * e1 + e2 * e2
                            if d2 <= h2:
                                count += 1  # itself included, as CGAL counts its search result
                                if d2 >= _EPS2:
                                    beta = math.exp(-s * d2) * w[k]
                                    beta = beta / math.sqrt(d2) if l1 else beta / d2
                                    rden += beta
                                    r0 += beta * e0
                                    r1 += beta * e1
                                    r2 += beta * e2
                if count >= min_count and rden >= _WSUM_MIN:
                    n0 += mu * r0 / rden
                    n1 += mu * r1 / rden
                    n2 += mu * r2 / rden
            o = order[i]
            x[o, 0] = n0
            x[o, 1] = n1
            x[o, 2] = n2
    return x


# ------------------------------------------------------------------------------------------- API
def _start(points: np.ndarray, rng: np.random.Generator, fraction: float, n_out: int | None):
    """The data (float64) and the initial subset drawn from ``rng``; None for no points."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    if n == 0:
        return None
    m = min(int(n_out) if n_out is not None else max(1, int(round(fraction * n))), n)  # CGAL: ⌊fraction · N⌋
    return p, p[rng.choice(n, size=m, replace=False)].copy()


def wlop(points: np.ndarray, rng: np.random.Generator, fraction: float = 0.25, radius: float = 1.0,
         iterations: int = 20, mu: float = MU_CGAL, n_out: int | None = None, kernel: str = "cgal",
         uniform: bool | None = None, init: np.ndarray | None = None) -> np.ndarray:
    """WLOP of ``points`` (N,3): returns (M,3) float64 with M = round(fraction·N) (or ``n_out``).

    ``radius`` is the support h; ``mu`` the repulsion weight μ ∈ [0, 0.5); ``kernel`` "cgal" or
    "huang" and ``uniform`` (v_j on/off; None: the kernel's default) as in the module docstring; the
    initial subset is drawn from ``rng``, or given as ``init`` (M, 3)."""
    s, l1, min_count, use_v = _params(kernel, float(radius), uniform)
    start = _start(points, rng, fraction, n_out) if init is None else (
        np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3), np.array(init, dtype=np.float64).reshape(-1, 3))
    if start is None:
        return np.zeros((0, 3))
    p, x = start
    h = float(radius)
    lo, cell, dims = _grid_shape(p, h)
    inv = 1.0 / cell
    pstart, order = _bin(p, lo, inv, dims)
    ps = np.ascontiguousarray(p[order])
    inv_v = _input_density(ps, pstart, lo, inv, dims, h * h, s) if use_v else np.ones(len(p))
    return _iterate(np.ascontiguousarray(x), ps, inv_v, pstart, lo, inv, dims, h * h, s, float(mu), l1, min_count,
                    int(iterations))


def wlop_numpy(points: np.ndarray, rng: np.random.Generator, fraction: float = 0.25, radius: float = 1.0,
               iterations: int = 20, mu: float = MU_CGAL, n_out: int | None = None, kernel: str = "cgal",
               uniform: bool | None = None, init: np.ndarray | None = None) -> np.ndarray:
    """The same iteration with k-d tree neighbour lists and ``np.bincount`` sums: the reference the
    numba passes are tested against (slower, simpler to read)."""
    s, l1, min_count, use_v = _params(kernel, float(radius), uniform)
    start = _start(points, rng, fraction, n_out) if init is None else (
        np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3), np.array(init, dtype=np.float64).reshape(-1, 3))
    if start is None:
        return np.zeros((0, 3))
    p, x = start
    h = float(radius)
    n, m = len(p), len(x)
    tree_p = cKDTree(p)
    inv_v = np.ones(n)
    if use_v:
        pr = tree_p.query_pairs(h, output_type="ndarray")
        d2 = np.sum((p[pr[:, 0]] - p[pr[:, 1]]) ** 2, axis=1)
        t = np.where(d2 >= _EPS2_V, np.exp(-s * d2), 0.0)
        inv_v = 1.0 / (1.0 + np.bincount(pr[:, 0], t, n) + np.bincount(pr[:, 1], t, n))
    for _ in range(int(iterations)):
        tree_x = cKDTree(x)
        # attraction: a weighted local mean (CGAL, L2) or median (Huang, L1) of the data within h
        nb_p = tree_x.query_ball_tree(tree_p, h)
        i = np.repeat(np.arange(m), [len(q) for q in nb_p])
        j = np.fromiter((k for q in nb_p for k in q), np.int64, len(i))
        d2 = np.sum((p[j] - x[i]) ** 2, axis=1)
        keep = d2 >= _EPS2
        i, j, d2 = i[keep], j[keep], d2[keep]
        a = np.exp(-s * d2) * inv_v[j]
        if l1:
            a /= np.sqrt(d2)
        den = np.bincount(i, a, m)
        att = np.stack([np.bincount(i, a * p[j, c], m) for c in range(3)], axis=1)
        new = x.copy()
        has = den >= _WSUM_MIN
        new[has] = att[has] / den[has, None]
        # repulsion among the samples, weighted by their neighbours' densities w
        nb_x = tree_x.query_ball_tree(tree_x, h)
        count = np.array([len(q) for q in nb_x])  # itself included
        i = np.repeat(np.arange(m), count)
        j = np.fromiter((k for q in nb_x for k in q), np.int64, len(i))
        diff = x[i] - x[j]
        d2 = np.sum(diff * diff, axis=1)
        w = 1.0 + np.bincount(i, np.exp(-s * d2), m)  # itself included (θ(0) = 1), as in CGAL
        keep = d2 >= _EPS2
        i, j, diff, d2 = i[keep], j[keep], diff[keep], d2[keep]
        t = np.exp(-s * d2)
        if mu > 0:
            beta = t * w[j] / (np.sqrt(d2) if l1 else d2)
            rden = np.bincount(i, beta, m)
            rep = np.stack([np.bincount(i, beta * diff[:, c], m) for c in range(3)], axis=1)
            got = (count >= min_count) & (rden >= _WSUM_MIN)
            new[got] += mu * rep[got] / rden[got, None]
        x = new
    return x


def cgal_wlop(points: np.ndarray, fraction: float = 0.25, radius: float = 1.0, iterations: int = 20,
              uniform: bool = False) -> np.ndarray:
    """CGAL's ``wlop_simplify_and_regularize_point_set`` on a numpy array (the peer; PyPI ``cgal``).

    Python signature (cgal 6.0.1): ``(input: Point_set_3, output: Point_set_3, select_percentage=5.,
    neighbor_radius=-1., number_of_iterations=35, require_uniform_sampling=False)``."""
    from CGAL import CGAL_Point_set_processing_3 as psp
    from CGAL.CGAL_Kernel import Point_3
    from CGAL.CGAL_Point_set_3 import Point_set_3

    src, out = Point_set_3(), Point_set_3()
    for q in np.asarray(points, dtype=np.float64):
        src.insert(Point_3(float(q[0]), float(q[1]), float(q[2])))
    psp.wlop_simplify_and_regularize_point_set(src, out, float(fraction) * 100.0, float(radius), int(iterations),
                                               bool(uniform))
    return np.array([[q.x(), q.y(), q.z()] for q in out.points()], dtype=np.float64).reshape(-1, 3)
