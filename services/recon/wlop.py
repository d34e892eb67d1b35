"""Weighted locally optimal projection (WLOP), Huang et al. 2009, after Lipman et al. 2007 (LOP).

A random subset X of the input P is iterated toward the data; each step (Huang et al., Eq. 4):

    x_i ← Σ_j p_j (α_ij / v_j) / Σ_j (α_ij / v_j)                                  attraction to the data
        + μ · Σ_i' (x_i − x_i') (w_i' β_ii') / Σ_i' (w_i' β_ii')                   repulsion among X

    v_j = 1 + Σ_j' θ(‖p_j − p_j'‖)   input density: dense regions of P attract less
    w_i = 1 + Σ_i' θ(‖x_i − x_i'‖)   output density: dense regions of X repel more

Two kernels, both computed here with the same vectorised sums:

* ``kernel="huang"`` — the paper's: θ(r) = exp(−r²/(h/4)²), α = θ(r)/r (LOP's L1 median),
  β = θ(r)·|η'(r)|/r with η(r) = −r, i.e. θ(r)/r.
* ``kernel="cgal"`` (default) — CGAL's ``wlop_simplify_and_regularize_point_set`` (read in its
  header, ``compute_update_sample_point``): θ(r) = exp(−4r²/h²) (twice as wide for the same h),
  α = θ(r) (an L2 local mean), β = θ(r)/r², repulsion only with at least 3 neighbours; CGAL applies
  v_j only with ``require_uniform_sampling``, we always do (LiDAR density falls with range).

We default to CGAL's kernel, measured, not by taste: the L1 median's 1/r weight is singular at the
data, so each x_i stays with the returns nearest to it, and the repulsion's out-of-surface component
is never pulled back. On a 20 m × 20 m plane with 0.1 m Gaussian noise (h = 1 m, μ = 0.45, 20
iterations) the paper's kernel *raised* the mean out-of-plane distance from 0.080 m to 0.118 m (0.031 m
with μ = 0), while the L2 kernel brought it to ~0.01 m, as CGAL does. Airborne returns are worse
still for an L1 median: a pose error moves a whole scan, so a roof is a stack of offset layers,
and the median sticks to one layer where the mean averages them (Table 4's metric).

``wlop`` runs each iteration as one numba pass over neighbour lists from scipy's k-d tree;
``wlop_numpy`` is the same iteration in plain numpy (``np.bincount`` sums), the oracle it is tested
against.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _theta(d2: np.ndarray, h: float, kernel: str = "huang") -> np.ndarray:
    """exp(−r²/(h/4)²) (Huang et al., LOP) or exp(−4r²/h²) (CGAL)."""
    return np.exp(-d2 / (h / 4.0) ** 2) if kernel == "huang" else np.exp(-4.0 * d2 / (h * h))


def _pairs(tree_a: cKDTree, tree_b: cKDTree, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, r) for every a_i, b_j closer than h."""
    m = tree_a.sparse_distance_matrix(tree_b, h, output_type="ndarray")
    return m["i"].astype(np.int64), m["j"].astype(np.int64), m["v"]


def density_weights(points: np.ndarray, h: float, tree: cKDTree | None = None, kernel: str = "huang") -> np.ndarray:
    """1 + Σ over the other points of θ(distance): v_j for P, w_i for X."""
    tree = cKDTree(points) if tree is None else tree
    pairs = tree.query_pairs(h, output_type="ndarray")
    w = np.ones(len(points))
    if len(pairs):
        d2 = np.sum((points[pairs[:, 0]] - points[pairs[:, 1]]) ** 2, axis=1)
        t = _theta(d2, h, kernel)
        w += np.bincount(pairs[:, 0], t, len(points)) + np.bincount(pairs[:, 1], t, len(points))
    return w


_KERNELS: dict = {}


def _step_kernel():
    """One WLOP step as scatter-adds over unsorted candidate pairs, compiled once with numba."""
    if "step" in _KERNELS:
        return _KERNELS["step"]
    import numba

    @numba.njit(cache=True)
    def step(x, p, inv_v, ai, aj, ri, rj, h, mu, l1):
        m = x.shape[0]
        h2 = h * h
        s = 16.0 / h2 if l1 else 4.0 / h2  # θ(r) = exp(−s r²)
        eps2 = (1e-10 * h) ** 2
        # attraction: Σ_j α_ij/v_j p_j and Σ_j α_ij/v_j over the data pairs (i, j)
        den = np.zeros(m)
        acc = np.zeros((m, 3))
        for q in range(ai.shape[0]):
            i = ai[q]
            j = aj[q]
            e0 = p[j, 0] - x[i, 0]
            e1 = p[j, 1] - x[i, 1]
            e2 = p[j, 2] - x[i, 2]
            d2 = e0 * e0 + e1 * e1 + e2 * e2
            if d2 >= h2 or d2 <= eps2:
                continue
            wt = np.exp(-s * d2) * inv_v[j]
            if l1:
                wt /= np.sqrt(d2)
            den[i] += wt
            acc[i, 0] += wt * p[j, 0]
            acc[i, 1] += wt * p[j, 1]
            acc[i, 2] += wt * p[j, 2]
        # output densities w_i = 1 + Σ θ over the unordered sample pairs (a, b)
        w = np.ones(m)
        th = np.zeros(ri.shape[0])
        for q in range(ri.shape[0]):
            a = ri[q]
            b = rj[q]
            d2 = 0.0
            for c in range(3):
                t = x[a, c] - x[b, c]
                d2 += t * t
            if d2 < h2 and d2 > eps2:
                th[q] = np.exp(-s * d2)
                w[a] += th[q]
                w[b] += th[q]
        # repulsion: Σ (x_a − x_b) w_b β_ab and Σ w_b β_ab, both directions of each pair
        rden = np.zeros(m)
        rep = np.zeros((m, 3))
        cnt = np.zeros(m, np.int64)
        if mu > 0.0:
            for q in range(ri.shape[0]):
                if th[q] == 0.0:
                    continue
                a = ri[q]
                b = rj[q]
                e0 = x[a, 0] - x[b, 0]
                e1 = x[a, 1] - x[b, 1]
                e2 = x[a, 2] - x[b, 2]
                d2 = e0 * e0 + e1 * e1 + e2 * e2
                beta = th[q] / np.sqrt(d2) if l1 else th[q] / d2
                wa = w[b] * beta
                wb = w[a] * beta
                rden[a] += wa
                rden[b] += wb
                rep[a, 0] += wa * e0
                rep[a, 1] += wa * e1
                rep[a, 2] += wa * e2
                rep[b, 0] -= wb * e0
                rep[b, 1] -= wb * e1
                rep[b, 2] -= wb * e2
                cnt[a] += 1
                cnt[b] += 1
        out = x.copy()
        for i in range(m):
            if den[i] > 0.0:
                for c in range(3):
                    out[i, c] = acc[i, c] / den[i]
            if rden[i] > 0.0 and (l1 or cnt[i] >= 3):
                for c in range(3):
                    out[i, c] += mu * rep[i, c] / rden[i]
        return out

    _KERNELS["step"] = step
    return step


def _start(points: np.ndarray, rng: np.random.Generator, fraction: float, radius: float, n_out: int | None,
           kernel: str):
    """What both implementations start from: the data, h, its k-d tree, the inverse density weights 1/v_j and
    the initial subset drawn from ``rng``; None for no points."""
    if kernel not in ("cgal", "huang"):
        raise ValueError(f"kernel {kernel!r}: 'cgal' or 'huang'")
    p = np.ascontiguousarray(points, dtype=np.float64)
    n = len(p)
    if n == 0:
        return None
    m = min(int(n_out) if n_out is not None else max(1, int(round(fraction * n))), n)
    h = float(radius)
    tree_p = cKDTree(p)
    inv_v = 1.0 / density_weights(p, h, tree_p, kernel)
    return p, h, tree_p, inv_v, p[rng.choice(n, size=m, replace=False)].copy()


def wlop(points: np.ndarray, rng: np.random.Generator, fraction: float = 0.25, radius: float = 1.0,
         iterations: int = 20, mu: float = 0.45, n_out: int | None = None, kernel: str = "cgal") -> np.ndarray:
    """WLOP of ``points`` (N,3): returns (M,3) float64 with M = round(fraction·N) (or ``n_out``).

    ``radius`` is the support h; ``mu`` the repulsion weight μ ∈ [0, 0.5); ``kernel`` "cgal" or
    "huang" (module docstring); the initial subset is drawn from ``rng``.

    Neighbour candidates are gathered once within 2 h (k-d tree) and gathered again only after
    some x_i has moved 0.5 h from where they were gathered, so every true neighbour within h is
    always among them; one numba pass per iteration then evaluates both sums over the candidates."""
    start = _start(points, rng, fraction, radius, n_out, kernel)
    if start is None:
        return np.zeros((0, 3))
    p, h, tree_p, inv_v, x = start
    step = _step_kernel()
    anchor = None
    for _ in range(int(iterations)):
        if anchor is None or np.max(np.sum((x - anchor) ** 2, axis=1)) > (0.5 * h) ** 2:
            anchor = x.copy()
            tree_x = cKDTree(x)
            ai, aj, _r = _pairs(tree_x, tree_p, 2.0 * h)
            pr = tree_x.query_pairs(2.0 * h, output_type="ndarray").astype(np.int64)
            ri, rj = np.ascontiguousarray(pr[:, 0]), np.ascontiguousarray(pr[:, 1])
        x = step(x, p, inv_v, ai, aj, ri, rj, h, float(mu), kernel == "huang")
    return x


def wlop_numpy(points: np.ndarray, rng: np.random.Generator, fraction: float = 0.25, radius: float = 1.0,
               iterations: int = 20, mu: float = 0.45, n_out: int | None = None, kernel: str = "cgal") -> np.ndarray:
    """The same iteration with plain numpy sums over exact neighbour lists: the reference the numba
    pass is tested against (slower, simpler to read)."""
    start = _start(points, rng, fraction, radius, n_out, kernel)
    if start is None:
        return np.zeros((0, 3))
    p, h, tree_p, inv_v, x = start
    m = len(x)
    l1 = kernel == "huang"
    eps = 1e-10 * max(h, 1e-12)
    for _ in range(int(iterations)):
        tree_x = cKDTree(x)
        # attraction: a weighted local median (Huang, L1) or mean (CGAL, L2) of the data around x_i
        i, j, r = _pairs(tree_x, tree_p, h)
        keep = r > eps
        i, j, r = i[keep], j[keep], r[keep]
        a = _theta(r * r, h, kernel) * inv_v[j]
        if l1:
            a /= r
        den = np.bincount(i, a, m)
        att = np.stack([np.bincount(i, a * p[j, c], m) for c in range(3)], axis=1)
        has = den > 0
        new = x.copy()
        new[has] = att[has] / den[has, None]
        # repulsion among the projected points, weighted by their own density
        pairs = tree_x.query_pairs(h, output_type="ndarray")
        if len(pairs) and mu > 0:
            a_idx, b_idx = pairs[:, 0], pairs[:, 1]
            diff = x[a_idx] - x[b_idx]
            r2 = np.sum(diff * diff, axis=1)
            rr = np.sqrt(r2)
            ok = rr > eps
            a_idx, b_idx, diff, r2, rr = a_idx[ok], b_idx[ok], diff[ok], r2[ok], rr[ok]
            t = _theta(r2, h, kernel)
            w = 1.0 + np.bincount(a_idx, t, m) + np.bincount(b_idx, t, m)
            beta = t / rr if l1 else t / r2  # Huang: θ(r)·|η'(r)|/r with η(r) = −r; CGAL: θ(r)/r²
            wb_a = w[b_idx] * beta  # weight of neighbour b seen from a
            wb_b = w[a_idx] * beta  # weight of neighbour a seen from b
            rden = np.bincount(a_idx, wb_a, m) + np.bincount(b_idx, wb_b, m)
            rep = np.stack([np.bincount(a_idx, wb_a * diff[:, c], m) - np.bincount(b_idx, wb_b * diff[:, c], m)
                            for c in range(3)], axis=1)
            got = rden > 0
            if not l1:  # CGAL repels only with at least 3 neighbours
                got &= (np.bincount(a_idx, minlength=m) + np.bincount(b_idx, minlength=m)) >= 3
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
