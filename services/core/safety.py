"""An action mask (a shield) from the closeness map M_c and the area bounds: which of the discrete
moves could not hit anything the map has seen within one C_step (beyond the paper, which learns
clearance only from the collision penalty C_col).

    mask = ActionShield(SafetyParams()).mask(closeness, position, bounds)   # (7,) bool, ACTIONS order

Definition. A move along the unit direction d sweeps a sphere of radius ρ = radius + margin along
the segment [x, x + C_step·d]: the capsule K_d. A cell (i, j) of M_c (Eqs. 2–7) holds only points
whose direction from x lies in the cell's azimuth/elevation rectangle and whose distance is at least
r_ij = M_c(i, j) · C_range (the cell's closest point; empty cells, M_c = 1, hold none within C_range).
A ray from x at angle θ to d leaves the convex capsule K_d (which contains x) at the distance

    s(θ) = ρ / sin θ               if θ < 90° and (ρ / sin θ) · cos θ ≤ C_step   (through the side)
         = C_step·cos θ + √(ρ² − C_step²·sin²θ)   if θ < 90° otherwise         (through the end cap)
         = ρ                        if θ ≥ 90°                                 (the start sphere)

which decreases as θ grows. With θ_ij the smallest angle between d and the cell's rectangle, the
cell can hold a point inside K_d only if r_ij < s(θ_ij); the move is masked if any cell can. So an
allowed move provably keeps every map point farther than ρ from the swept segment. A move whose end
point lies less than ρ inside the bounds along its own axis is masked too (the bounds count as walls, docs/design.md §4.4).
Hover never moves and is always allowed, so a mask always allows at least one action.

What the map has not seen (a wall between two sparse beams, a roof right below the sensor's ±15°
field of view) cannot be masked by M_c: ``margin`` buys room for the first. For the second, with
``descend_known_free`` and a :class:`~aerotwin.core.coverage.CoverageMap`, a descent (−z) is also
masked unless the box it sweeps below the drone, [x ± ρ, y ± ρ, z − C_step − ρ, z − ρ], is known free
space (``CoverageMap.known_free``: beams crossed it, or the drone was there, and it holds no point).

Obstacle memory. M_c holds one scan, and the paper LiDAR's ~19° azimuth steps often miss a 0.2 m pole
that an earlier scan hit. With ``memory`` and a coverage map, every accepted point p of the map stands for
a column: the city stands on the ground, so the space straight below a return is taken as solid
(``CoverageMap.column_top``: the highest point per fine column, the column's whole square counted). The
drone's sphere at centre x clears the column over the square Q with top t by
D(x) = √(h² + g²), h the horizontal distance from x to Q and g = max(0, z − t); along a move's
axis-aligned segment S its smallest value D(S) takes h between S and Q (a gap between two boxes) and
z the segment's lowest. A move is masked if D(S) < min(ρ, D(x)) for any column: it may not bring the drone
within ρ of a remembered column, nor nearer one it is already within ρ of (so it can always back away,
and a canopy or eave overhead, which this reading takes for a solid, never freezes it). A column the
drone's own position lies in never masks (D(x) = 0).

Rangers. With a reading of the drone's obstacle rangers (:mod:`aerotwin.core.rangers`: a ToF ranger along
each move axis, 8 × 8 zones over 45°, 4 m), a move is also masked if a return lies within
ρ_r = radius + ``ranger_margin`` of the segment it sweeps: they see what the LiDAR cannot, the space
right below the drone and a thin pole between two LiDAR columns. With a reading the roof rule below is not
applied (it guesses at what the downward ranger measures); without one (a field drone with no rangers)
it is.

The blind band. The paper LiDAR (1 m above the drone, lowest beam −15°, 10 m range) sees at most
10·sin 15° − 1 = 1.59 m below the drone's centre, anywhere; a descent sweeps C_step + ρ = 3.25 m below
it. So a descent to an altitude the drone has not been below cannot be shown free by anything it has
measured (known free space there comes only from having been lower): a roof 1.6–2.5 m below is
invisible from this altitude and from any higher one. What the map does show is a roof in the visible
band: its returns start ~3.7·(d + 1) m away for a roof d m below, never under the drone. The roof rule
(``roof_radius`` > 0, with the coverage map) reads that as "this roof may go on under me": a descent
not into known free space is masked while a column within ``roof_radius`` has its highest accepted
point in the swept band [z − C_step − ρ − roof_clearance, z + ρ] (:meth:`ActionShield.roof_clear`);
with ``blind_descent`` off also while no column within the radius holds any point (nothing seen
nearby: the drone cannot tell a street from a roof); ``blind_above`` allows such descents only from
that altitude up. The rule lowers the odds of a collision; in the blind band nothing removes them
(measured figures: README, "The learned policy against its baselines").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .rangers import AXES, RANGERS

# bus_schema.ACTIONS order: +x, -x, +y, -y, +z, -z, hover
DIRECTIONS = np.vstack([AXES, np.zeros((1, 3))])
_SIGN = tuple(float(DIRECTIONS[k, k // 2]) for k in range(6))  # +1 / −1 along each move's own axis


@dataclass(frozen=True)
class SafetyParams:
    """The shield's constants, each with its reason."""

    radius: float = 0.5
    """the drone's collision radius, m (the scenario's)."""
    margin: float = 0.75
    """extra clearance, m: the paper LiDAR's beams are ~19° apart in azimuth, so a wall is sampled every
    ~1.7 m at 5 m; most of a sampling gap is covered by this much room."""
    c_step: float = 2.0
    """C_step, m: the length of one move (the scenario's)."""
    c_range: float = 10.0
    """C_range, m: M_c's scale (the exploration core's)."""
    descend_known_free: bool = False
    """descend only into known free space (needs the coverage map): the sensor never sees straight down."""
    roof_radius: float = 6.0
    """m; > 0 masks a descent while a column of the coverage map within this horizontal distance has its highest
    accepted point (a roof seen) in the height band the descent sweeps (0 = off). 6 m: a roof up to 0.6 m below
    the drone shows within it; 8 and 10 m masked more safe descents than they saved (measured: README)."""
    roof_clearance: float = 0.5
    """m below the swept band that still counts as in it (the roof rule)."""
    blind_descent: bool = True
    """with the roof rule: allow a descent where no column within ``roof_radius`` holds any point."""
    blind_above: float = 0.0
    """m; with the roof rule, a descent into space not known free is allowed only from this altitude up."""
    ranger_margin: float = 0.25
    """m added to the radius for a ranger return (ρ_r): the zones are ~5.6° apart, so a 0.2 m pole fills a
    zone from 2 m in; a return is where the surface is, so no sampling gap needs covering as with M_c."""
    memory: bool = True
    """obstacle memory (needs the coverage map): no move may come within ρ of the column below an accepted
    point of any earlier scan (module docstring)."""


@nb.njit(cache=True)
def _closeness_clear(c, c_range, reach, ok):
    """ok[k] = False where a cell's closest point r_ij = M_c(i, j)·C_range (none where M_c = 1) lies inside s(θ_ij)."""
    n, m = c.shape
    for i in range(n):
        for j in range(m):
            v = np.float64(c[i, j])
            if v < 1.0:
                r = v * c_range
                for k in range(6):
                    if r < reach[k, i, j]:
                        ok[k] = False


@nb.njit(cache=True)
def _ranger_clear(ranges, rays, rr, c_step, ok):
    """ok[k] = False where a finite return q (relative to the drone) lies within ``rr`` of the segment 0 → C_step·d_k."""
    for s in range(ranges.shape[0]):
        for z in range(ranges.shape[1]):
            d = np.float64(ranges[s, z])
            if not np.isfinite(d):
                continue
            qx, qy, qz = rays[s, z, 0] * d, rays[s, z, 1] * d, rays[s, z, 2] * d
            for k in range(6):
                ax, sign = k // 2, 1.0 - 2.0 * (k % 2)
                t = min(max((qx, qy, qz)[ax] * sign, 0.0), c_step)
                ex = qx - (t * sign if ax == 0 else 0.0)
                ey = qy - (t * sign if ax == 1 else 0.0)
                ez = qz - (t * sign if ax == 2 else 0.0)
                if math.sqrt(ex * ex + ey * ey + ez * ez) < rr:
                    ok[k] = False


@nb.njit(cache=True)
def _remembered_clear(column_top, lo, c, x, rho, c_step, ok):
    """Obstacle memory over the columns within C_step + ρ of x (``ActionShield.remembered_clear``)."""
    reach = c_step + rho
    nu, nv = column_top.shape
    a0 = min(max(int(math.floor((x[0] - reach - lo[0]) / c)), 0), nu - 1)
    a1 = min(max(int(math.floor((x[1] - reach - lo[1]) / c)), 0), nv - 1)
    b0 = min(max(int(math.floor((x[0] + reach - lo[0]) / c)), 0), nu - 1)
    b1 = min(max(int(math.floor((x[1] + reach - lo[1]) / c)), 0), nv - 1)
    for u in range(a0, b0 + 1):
        for v in range(a1, b1 + 1):
            t = np.float64(column_top[u, v])
            if not t > x[2] - reach:  # lower than every point of every move: never within ρ
                continue
            q00, q01 = lo[0] + u * c, lo[1] + v * c  # the square's lower corner
            q10, q11 = q00 + c, q01 + c
            here = _box_distance(x[0], x[1], x[0], x[1], x[2], q00, q01, q10, q11, t)
            bound = min(rho, here)
            for k in range(6):
                ax, sign = k // 2, 1.0 - 2.0 * (k % 2)
                e0 = x[0] + (sign * c_step if ax == 0 else 0.0)
                e1 = x[1] + (sign * c_step if ax == 1 else 0.0)
                e2 = x[2] + (sign * c_step if ax == 2 else 0.0)
                d = _box_distance(min(x[0], e0), min(x[1], e1), max(x[0], e0), max(x[1], e1), min(x[2], e2),
                                  q00, q01, q10, q11, t)
                if d < bound - 1e-9:
                    ok[k] = False


@nb.njit(cache=True, inline="always")
def _box_distance(s00, s01, s10, s11, zlow, q00, q01, q10, q11, t):
    """D between the segment's x–y box [s0, s1] at lowest height zlow and the column over [q0, q1] with top t."""
    g0 = max(0.0, max(q00 - s10, s00 - q10))
    g1 = max(0.0, max(q01 - s11, s01 - q11))
    g = max(0.0, zlow - t)
    return math.sqrt((g0 * g0 + g1 * g1) + g * g)


def _exit_distance(theta: np.ndarray, rho: float, length: float) -> np.ndarray:
    """s(θ) of the module docstring, elementwise."""
    theta = np.asarray(theta, np.float64)
    sin, cos = np.sin(theta), np.cos(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        side = np.where(sin > 1e-12, rho / sin, np.inf)
        cap = length * cos + np.sqrt(np.maximum(0.0, rho * rho - (length * sin) ** 2))
        ahead = np.where(side * cos <= length, side, cap)
    return np.where(theta < math.pi / 2, ahead, rho)


def min_angles(n: int, m: int) -> np.ndarray:
    """(6, n, m): the smallest angle between each move direction (±x, ±y, ±z) and each cell's
    azimuth/elevation rectangle (cell (i, j): u ∈ [−π + i·2π/n, −π + (i+1)·2π/n], v ∈ [−2 + j·4/m, …],
    elevation φ = asin(v/2))."""
    du, dv = 2 * math.pi / n, 4.0 / m
    u0 = -math.pi + du * np.arange(n)
    u1 = u0 + du
    phi0 = np.arcsin(np.clip(-2.0 + dv * np.arange(m), -2, 2) / 2.0)
    phi1 = np.arcsin(np.clip(-2.0 + dv * (np.arange(m) + 1), -2, 2) / 2.0)
    out = np.empty((6, n, m))
    # horizontal moves: azimuth a; cos θ = cos φ · cos(u − a); the closest direction in the rectangle
    # takes the u nearest to a (wrapped) and the φ nearest to 0
    cos_phi_max = np.where((phi0 <= 0) & (phi1 >= 0), 1.0, np.maximum(np.cos(phi0), np.cos(phi1)))
    cos_phi_min = np.minimum(np.cos(phi0), np.cos(phi1))
    for k, a in enumerate((0.0, math.pi, math.pi / 2, -math.pi / 2)):
        # angular distance from a to the interval [u0, u1] on the circle
        centre = (u0 + u1) / 2
        gap = np.abs((centre - a + math.pi) % (2 * math.pi) - math.pi) - du / 2
        gap = np.maximum(gap, 0.0)
        cu = np.cos(gap)
        best = np.where(cu[:, None] >= 0, cu[:, None] * cos_phi_max[None, :], cu[:, None] * cos_phi_min[None, :])
        out[k] = np.arccos(np.clip(best, -1.0, 1.0))
    out[4] = np.broadcast_to(math.pi / 2 - phi1, (n, m))  # +z: the highest elevation is the closest
    out[5] = np.broadcast_to(math.pi / 2 + phi0, (n, m))  # −z: the lowest
    return out


class ActionShield:
    """The mask of the module docstring for one map size (the per-cell angles are computed once)."""

    def __init__(self, params: SafetyParams | None = None, n: int = 32, m: int = 16):
        self.params = params if params is not None else SafetyParams()
        p = self.params
        self.n, self.m = int(n), int(m)
        self.rho = p.radius + p.margin
        self._reach = _exit_distance(min_angles(self.n, self.m), self.rho, p.c_step)  # (6, n, m) s(θ_ij), m

    def collision_free(self, closeness: np.ndarray) -> np.ndarray:
        """(6,) bool over ±x, ±y, ±z: no cell of M_c can hold a point inside the move's capsule."""
        c = np.ascontiguousarray(closeness).reshape(self.n, self.m)
        ok = np.ones(6, bool)
        _closeness_clear(c, float(self.params.c_range), self._reach, ok)
        return ok

    def mask(self, closeness: np.ndarray, position: np.ndarray | None = None, bounds=None,
             actions: tuple | None = None, coverage=None, ranges: np.ndarray | None = None) -> np.ndarray:
        """(7,) bool in ``bus_schema.ACTIONS`` order (or over ``actions``, ids into it): True = allowed.
        ``ranges``: the rangers' (6, Z) reading (:mod:`aerotwin.core.rangers`), or None where there is none."""
        ok = np.ones(7, bool)
        ok[:6] = self.collision_free(closeness)
        p = self.params
        if ranges is not None:
            ok[:6] &= self.ranger_clear(ranges)
        roof = p.roof_radius > 0 and ranges is None
        if (p.descend_known_free or roof) and coverage is not None and position is not None and ok[5]:
            x = np.asarray(position, np.float64).reshape(3)
            r = self.rho
            free = coverage.known_free(x + [-r, -r, -p.c_step - r], x + [r, r, -r])
            ok[5] = free or (roof and self.roof_clear(coverage, x))
        if position is not None and bounds is not None:
            b = np.asarray(bounds, np.float64).reshape(6).tolist()
            x = np.asarray(position, np.float64).reshape(3).tolist()
            for k in range(6):  # only the coordinate the move changes (the others stay as they are)
                axis = k // 2
                end = x[axis] + _SIGN[k] * self.params.c_step
                if not b[axis] + self.rho <= end <= b[axis + 3] - self.rho:
                    ok[k] = False
        if p.memory and coverage is not None and position is not None and ok[:6].any():
            ok[:6] &= self.remembered_clear(coverage, position)
        ok[6] = True
        return ok if actions is None else ok[list(actions)]

    def ranger_clear(self, ranges: np.ndarray) -> np.ndarray:
        """(6,) bool over ±x, ±y, ±z: no ranger return lies within ρ_r of the move's segment."""
        r = np.asarray(ranges)
        if r.shape != (6, RANGERS.zones * RANGERS.zones):
            raise ValueError(f"ranges must be (6, {RANGERS.zones * RANGERS.zones}), got {r.shape}")
        ok = np.ones(6, bool)
        _ranger_clear(np.ascontiguousarray(r), RANGERS.rays, self.params.radius + self.params.ranger_margin,
                      float(self.params.c_step), ok)
        return ok

    def remembered_clear(self, coverage, position) -> np.ndarray:
        """(6,) bool over ±x, ±y, ±z: obstacle memory (module docstring) allows the move."""
        x = np.asarray(position, np.float64).reshape(3)
        ok = np.ones(6, bool)
        _remembered_clear(coverage.column_top, coverage.lo, float(coverage.params.column_cell), x, self.rho,
                          float(self.params.c_step), ok)
        return ok

    def roof_clear(self, coverage, position) -> bool:
        """The roof rule: no column within ``roof_radius`` (horizontally, from the drone to the column's
        rectangle) has its highest accepted point in [z − C_step − ρ − clearance, z + ρ]; with
        ``blind_descent`` off, also some column within the radius holds a point."""
        p = self.params
        x = np.asarray(position, np.float64).reshape(3)
        cov = coverage
        c = cov.params.cell
        r = p.roof_radius
        a = cov.cell_of(x - [r, r, 0.0])
        b = cov.cell_of(x + [r, r, 0.0])
        top = cov.top[a[0]:b[0] + 1, a[1]:b[1] + 1]
        ii = np.arange(a[0], b[0] + 1)
        jj = np.arange(a[1], b[1] + 1)
        # horizontal distance from x to each column's rectangle
        dx = np.maximum(0.0, np.maximum(cov.lo[0] + ii * c - x[0], x[0] - (cov.lo[0] + (ii + 1) * c)))
        dy = np.maximum(0.0, np.maximum(cov.lo[1] + jj * c - x[1], x[1] - (cov.lo[1] + (jj + 1) * c)))
        near = np.hypot(dx[:, None], dy[None, :]) <= r
        lo = x[2] - p.c_step - self.rho - p.roof_clearance
        hi = x[2] + self.rho
        if x[2] < p.blind_above or ((top >= lo) & (top <= hi) & near).any():
            return False
        return bool(p.blind_descent or (np.isfinite(top) & near).any())
