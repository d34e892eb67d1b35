"""The novelty filter (the paper's Algorithm 1, docs/design.md §4.1) on an incremental voxel hash.

A new point p of scan P_t is kept iff it lies within C_range of the drone and its distance to every
point of O_{t-1} ∪ V_t (the map so far, plus the points of this scan accepted before it) is at
least δ_ob. The result equals that definition exactly; the spatial index only makes it fast:

* the map is a hash of cubic cells of side 2·δ_ob, so any point closer than δ_ob to p lies in one of
  the cells that p's δ-box touches — 2 × 2 × 2 of them, p's own cell first (it holds the conflicting
  point most often); the range widens by a 1e-6-cell margin so that float rounding can never hide
  a neighbour, and a cell whose box is farther than δ_ob from p is skipped;
* the slot of a cell is its 2 × 2 × 2 group's hash times 8 plus its place in the group, so the cells a
  point looks up share cache lines (linear probing, ≤ 0.75 occupied cells per slot);
* an occupancy bitmap, one 64-bit word per 4 × 4 × 4 cells (one word per 16 slots; blocks that share a
  word share it, which only costs a lookup), says for sure that a cell is empty: most of the neighbour
  cells of a new point are, and are then never probed;
* an accepted point is inserted at once, so later points of the same scan see it (the V_t term).

Why these: profiled on bench/novelty.py (docs/results.md has the figures), the Python side
of a scan is ~0.2 ms (1–3 % at every size) and the growth of the arrays 10–13 % at 10^5; the rest is
the kernel waiting on memory — a new point looks up ~5.4 cells, 4.6 of them empty — so the layout, not
the arithmetic, sets the speed.

Distances are computed in float64 from the float32 coordinates, as
``sqrt(dx*dx + dy*dy + dz*dz)``, and compared with ``>= δ_ob`` (kept) and ``<= C_range`` (kept);
the brute-force oracle in the tests does the same arithmetic.

Memory per stored point, index included: position 12 B + sensor origin 12 B (float32), scan id 4 B
(the scan table holds its drone and capture time), chain link 4 B; growable arrays with ×1.125 steps,
grown only when a point must be stored (a bulk ``add`` allocates exactly); 4 B per hash slot (a 5-bit
fingerprint and the chain head: a probe reads a point only when the fingerprints agree) with 1.33–2.7
slots per occupied cell, and 0.5 B per slot of bitmap. ``bench/novelty.py`` reports the measured
figure, array slack included (≤ 40 B on its maps). The cell side 2·δ_ob was chosen by measurement:
against δ_ob and 3·δ_ob, it is the fastest on volumetric data and close to the fastest on surfaces.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_EMPTY = np.int32(-1)
_IDX = np.int64((1 << 26) - 1)  # slot value = 5-bit fingerprint << 26 | point index
MAX_POINTS = (1 << 26) - 1  # 67 M points per map (2.7 GB): beyond, split the map by area
_MAX_LOAD = 0.75  # occupied cells per hash slot before the table doubles (linear probing stays short)
_FACE_EPS = 1e-6  # cell-coordinate distance to a face within which the neighbour range is widened
_SLOTS_PER_WORD = 16  # occupancy bitmap: one 64-bit word (4 × 4 × 4 cells) per 16 hash slots
_PRUNE = 1.0 + 1e-5  # a neighbour cell is skipped when its box lies farther than δ·(1 + 5e-6)


@nb.njit(cache=True, inline="always")
def _cell(x: float, inv: float) -> int:
    return np.int64(math.floor(x * inv))


@nb.njit(cache=True, inline="always")
def _hash(cx: int, cy: int, cz: int) -> int:
    """A well-mixed 64-bit hash of a cell: low bits pick the slot, bits 40–44 the fingerprint."""
    h = cx * np.int64(-7046029254386353131) + cy * np.int64(-4658895280553007687) + cz * np.int64(1609587929392839161)
    h ^= h >> np.int64(31)
    h *= np.int64(-4265267296055464877)
    h ^= h >> np.int64(29)
    return h


@nb.njit(cache=True, inline="always")
def _find(heads, P, cx, cy, cz, inv, mask):
    """Cell (cx, cy, cz) in the slot table: (slot, head point, fingerprint); head = -1 and slot = the
    empty slot to use when the cell is absent. A slot holds fingerprint << 26 | head (-1: empty), so
    a probe reads a point (to compare its cell) only when the 5-bit fingerprints agree."""
    g = _hash(cx >> np.int64(1), cy >> np.int64(1), cz >> np.int64(1))
    par = ((cx & np.int64(1)) << np.int64(2)) | ((cy & np.int64(1)) << np.int64(1)) | (cz & np.int64(1))
    s = ((g << np.int64(3)) | par) & mask
    fp = ((g >> np.int64(40)) + par * np.int64(13)) & np.int64(31)
    while True:
        v = np.int64(heads[s])
        if v < 0:
            return s, np.int64(-1), fp
        if (v >> np.int64(26)) == fp:
            j = v & _IDX
            if (_cell(np.float64(P[j, 0]), inv) == cx and _cell(np.float64(P[j, 1]), inv) == cy
                    and _cell(np.float64(P[j, 2]), inv) == cz):
                return s, j, fp
        s = (s + 1) & mask


@nb.njit(cache=True, inline="always")
def _occ_word(cx, cy, cz, wmask):
    """Word of the occupancy bitmap that holds cell (cx, cy, cz): one 64-bit word per 4 × 4 × 4 cells."""
    return _hash(cx >> np.int64(2), cy >> np.int64(2), cz >> np.int64(2)) & wmask


@nb.njit(cache=True, inline="always")
def _occ_bit(cx, cy, cz):
    return np.uint64(1) << np.uint64(((cx & np.int64(3)) << np.int64(4)) | ((cy & np.int64(3)) << np.int64(2))
                                     | (cz & np.int64(3)))


@nb.njit(cache=True)
def _occ_fill(occ, heads, P, inv):
    """Set the bit of every occupied cell (after the table or the bitmap changed size)."""
    occ[:] = 0
    wmask = np.int64(occ.shape[0] - 1)
    for s in range(heads.shape[0]):
        v = heads[s]
        if v >= 0:
            j = np.int64(v) & _IDX
            cx = _cell(np.float64(P[j, 0]), inv)
            cy = _cell(np.float64(P[j, 1]), inv)
            cz = _cell(np.float64(P[j, 2]), inv)
            occ[_occ_word(cx, cy, cz, wmask)] |= _occ_bit(cx, cy, cz)


@nb.njit(cache=True)
def _rehash(heads_new, heads_old, P, inv, mask):
    """Move every cell's chain head into the larger slot table (the chains themselves stay)."""
    for s in range(heads_old.shape[0]):
        v = heads_old[s]
        if v >= 0:
            j = np.int64(v) & _IDX
            slot, _, _ = _find(heads_new, P, _cell(np.float64(P[j, 0]), inv), _cell(np.float64(P[j, 1]), inv),
                               _cell(np.float64(P[j, 2]), inv), inv, mask)
            heads_new[slot] = v


@nb.njit(cache=True, inline="always")
def _conflict(j, px, py, pz, P, nxt, d2_lo, d2_hi, delta):
    """Any point of the chain from j closer than δ to p?"""
    while j >= 0:
        dx = px - np.float64(P[j, 0])
        dy = py - np.float64(P[j, 1])
        dz = pz - np.float64(P[j, 2])
        dd = dx * dx + dy * dy + dz * dz
        if dd < d2_hi:
            if dd < d2_lo or math.sqrt(dd) < delta:
                return True
        j = nxt[j]
    return False


@nb.njit(cache=True, inline="always")
def _gap(k, t):
    """Distance, in cells, from coordinate t to the cell [k, k + 1)."""
    return max(k - t, t - (k + 1), 0.0)


@nb.njit(cache=True)
def _insert(pts, org, org_per_point, pos, c_range, check, delta, inv, start, accepted,
            P, O, S, nxt, heads, mask, n, ncells, cell_limit, cap, scan_id, occ):
    """Run Algorithm 1 over pts[start:]; stop early when the point arrays are full or the table
    needs to grow. Returns (index reached, n, ncells)."""
    d2 = delta * delta
    cr2_lo = c_range * c_range * (1.0 - 1e-12)
    cr2_hi = c_range * c_range * (1.0 + 1e-12)
    r = delta * inv  # δ in cells
    r2p = r * r * _PRUNE  # a cell whose box is farther than this (squared, in cells) cannot conflict
    d2_lo = d2 * (1.0 - 1e-12)  # below this, d < δ without a square root; between, decide with sqrt
    d2_hi = d2 * (1.0 + 1e-12)
    N = pts.shape[0]
    i = start
    big = np.int64(1) << np.int64(62)
    wmask = np.int64(occ.shape[0] - 1)
    lcx, lcy, lcz, lslot, lhead, lfp = big, big, big, np.int64(-1), np.int64(-1), np.int64(0)
    while i < N:
        px = np.float64(pts[i, 0])
        py = np.float64(pts[i, 1])
        pz = np.float64(pts[i, 2])
        ok = math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)
        if ok and check:
            ex = px - pos[0]
            ey = py - pos[1]
            ez = pz - pos[2]
            e2 = ex * ex + ey * ey + ez * ez
            if e2 > cr2_lo:  # near or past the edge: decide exactly as ‖p − x‖ ≤ C_range
                ok = e2 <= cr2_hi and math.sqrt(e2) <= c_range
        if not ok:
            accepted[i] = False
            i += 1
            continue
        tx = px * inv
        ty = py * inv
        tz = pz * inv
        cx = np.int64(math.floor(tx))
        cy = np.int64(math.floor(ty))
        cz = np.int64(math.floor(tz))
        # p's own cell first: on a surface sampled at δ it holds the conflicting point most often.
        # Consecutive points of a scan often share a cell: reuse the last lookup then.
        if cx == lcx and cy == lcy and cz == lcz:
            own_slot, own_head, own_fp = lslot, lhead, lfp
        elif occ[_occ_word(cx, cy, cz, wmask)] & _occ_bit(cx, cy, cz):
            own_slot, own_head, own_fp = _find(heads, P, cx, cy, cz, inv, mask)
            lcx, lcy, lcz, lslot, lhead, lfp = cx, cy, cz, own_slot, own_head, own_fp
        else:  # an empty cell for sure: its slot is looked up only if p is stored
            own_slot, own_head, own_fp = np.int64(-1), np.int64(-1), np.int64(0)
            lcx, lcy, lcz, lslot, lhead, lfp = cx, cy, cz, own_slot, own_head, own_fp
        if check:
            ok = not _conflict(own_head, px, py, pz, P, nxt, d2_lo, d2_hi, delta)
        if ok and check:
            # every cell that can hold a point closer than δ (r cells), widened by a rounding margin
            lox = np.int64(math.floor(tx - r - _FACE_EPS))
            hix = np.int64(math.floor(tx + r + _FACE_EPS))
            loy = np.int64(math.floor(ty - r - _FACE_EPS))
            hiy = np.int64(math.floor(ty + r + _FACE_EPS))
            loz = np.int64(math.floor(tz - r - _FACE_EPS))
            hiz = np.int64(math.floor(tz + r + _FACE_EPS))
            for kx in range(lox, hix + 1):
                gx = _gap(kx, tx)
                gx2 = gx * gx
                if gx2 >= r2p:
                    continue
                for ky in range(loy, hiy + 1):
                    gy = _gap(ky, ty)
                    gxy = gx2 + gy * gy
                    if gxy >= r2p:
                        continue
                    for kz in range(loz, hiz + 1):
                        if kx == cx and ky == cy and kz == cz:
                            continue  # done first
                        gz = _gap(kz, tz)
                        if gxy + gz * gz >= r2p:
                            continue
                        if not (occ[_occ_word(kx, ky, kz, wmask)] & _occ_bit(kx, ky, kz)):
                            continue  # empty for sure
                        _, j, _ = _find(heads, P, kx, ky, kz, inv, mask)
                        if _conflict(j, px, py, pz, P, nxt, d2_lo, d2_hi, delta):
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
        if ok and (n >= cap or (own_head < 0 and ncells >= cell_limit)):
            return i, n, ncells  # full: grow, then decide p again (nothing of it was stored)
        if ok:
            P[n, 0] = pts[i, 0]
            P[n, 1] = pts[i, 1]
            P[n, 2] = pts[i, 2]
            if org_per_point:
                O[n, 0] = org[i, 0]
                O[n, 1] = org[i, 1]
                O[n, 2] = org[i, 2]
            else:
                O[n, 0] = org[0, 0]
                O[n, 1] = org[0, 1]
                O[n, 2] = org[0, 2]
            S[n] = scan_id
            nxt[n] = own_head
            if own_head < 0:
                if own_slot < 0:
                    own_slot, _, own_fp = _find(heads, P, cx, cy, cz, inv, mask)
                    lslot, lfp = own_slot, own_fp
                occ[_occ_word(cx, cy, cz, wmask)] |= _occ_bit(cx, cy, cz)
                ncells += 1
            heads[own_slot] = np.int32((own_fp << np.int64(26)) | n)
            lhead = np.int64(n)  # the cached lookup is of this cell (set just above)
            n += 1
        accepted[i] = ok
        i += 1
    return i, n, ncells


@nb.njit(cache=True)
def _relink(P, nxt, heads, inv, mask, n, cell_limit):
    """Link points 0..n-1 into an empty slot table, as ``_insert`` links them (the newest point heads its
    cell's chain). Returns (points linked, cells): fewer than n when the table needs to grow first."""
    ncells = 0
    for j in range(n):
        if ncells >= cell_limit:
            return j, ncells
        slot, head, fp = _find(heads, P, _cell(np.float64(P[j, 0]), inv), _cell(np.float64(P[j, 1]), inv),
                               _cell(np.float64(P[j, 2]), inv), inv, mask)
        nxt[j] = head
        if head < 0:
            ncells += 1
        heads[slot] = np.int32((fp << np.int64(26)) | j)
    return n, ncells


@nb.njit(cache=True)
def _gather(heads, P, nxt, inv, mask, pos, radius, out):
    """Indices of the points within ``radius`` of ``pos`` (cells of the bounding box, chains walked)."""
    k = 0
    r2 = radius * radius
    rc = radius * inv * (1.0 + 1e-9) + _FACE_EPS
    t0 = pos[0] * inv
    t1 = pos[1] * inv
    t2 = pos[2] * inv
    for kx in range(np.int64(math.floor(t0 - rc)), np.int64(math.floor(t0 + rc)) + 1):
        gx = _gap(kx, t0)
        for ky in range(np.int64(math.floor(t1 - rc)), np.int64(math.floor(t1 + rc)) + 1):
            gy = _gap(ky, t1)
            if gx * gx + gy * gy > rc * rc:
                continue
            for kz in range(np.int64(math.floor(t2 - rc)), np.int64(math.floor(t2 + rc)) + 1):
                gz = _gap(kz, t2)
                if gx * gx + gy * gy + gz * gz > rc * rc:
                    continue
                _, j, _ = _find(heads, P, kx, ky, kz, inv, mask)
                while j >= 0:
                    dx = np.float64(P[j, 0]) - pos[0]
                    dy = np.float64(P[j, 1]) - pos[1]
                    dz = np.float64(P[j, 2]) - pos[2]
                    if dx * dx + dy * dy + dz * dz <= r2:
                        out[k] = j
                        k += 1
                    j = nxt[j]
    return k


class NoveltyMap:
    """The map O_t with its incremental index. ``NoveltyMap(delta=0.2, max_range=60.0)``.

    ``insert(points, position, origins=None, drone=0, t=0.0)`` runs Algorithm 1 on one scan (world
    frame) and returns the (N,) bool mask of accepted points; ``points``, ``origins``, ``drones`` and
    ``times`` give every stored point's position, sensor origin, drone index and capture time.
    """

    def __init__(self, delta: float, max_range: float, capacity: int = 0, cell_factor: float = 2.0):
        if not (delta > 0 and math.isfinite(delta)):
            raise ValueError(f"delta must be a positive number, got {delta}")
        if not max_range > 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.delta = float(delta)
        self.max_range = float(max_range)
        self.cell = float(cell_factor) * self.delta  # cell side (see bench/novelty.py for the choice)
        self._inv = 1.0 / self.cell
        self._alloc(max(int(capacity), 1024))
        self._scan_t = np.zeros(64, np.float64)
        self._scan_drone = np.zeros(64, np.int32)
        self._nscans = 0

    # ------------------------------------------------------------------ storage
    def _alloc(self, cap: int) -> None:
        self._P = np.empty((cap, 3), np.float32)
        self._O = np.empty((cap, 3), np.float32)
        self._S = np.empty(cap, np.uint32)
        self._next = np.empty(cap, np.int32)
        self._heads = np.full(1024, _EMPTY, np.int32)
        self._occ = np.zeros(1024 // _SLOTS_PER_WORD, np.uint64)
        self._n = 0
        self._ncells = 0

    def _grow_points(self, need: int) -> None:
        cap = self._P.shape[0]
        new = max(need, cap + cap // 8, 1024)  # ×1.125: little slack, amortised O(1) copies
        for name in ("_P", "_O"):
            a = np.empty((new, 3), np.float32)
            a[: self._n] = getattr(self, name)[: self._n]
            setattr(self, name, a)
        for name, dt in (("_S", np.uint32), ("_next", np.int32)):
            a = np.empty(new, dt)
            a[: self._n] = getattr(self, name)[: self._n]
            setattr(self, name, a)

    def _grow_table(self) -> None:
        size = self._heads.shape[0] * 2
        heads = np.full(size, _EMPTY, np.int32)
        _rehash(heads, self._heads, self._P, self._inv, np.int64(size - 1))
        self._heads = heads
        self._occ = np.zeros(size // _SLOTS_PER_WORD, np.uint64)
        _occ_fill(self._occ, heads, self._P, self._inv)

    def _new_scan(self, drone: int, t: float) -> int:
        if self._nscans == self._scan_t.shape[0]:
            self._scan_t = np.concatenate([self._scan_t, np.zeros_like(self._scan_t)])
            self._scan_drone = np.concatenate([self._scan_drone, np.zeros_like(self._scan_drone)])
        k = self._nscans
        self._scan_t[k] = t
        self._scan_drone[k] = drone
        self._nscans += 1
        return k

    # ------------------------------------------------------------------ API
    def insert(self, points: np.ndarray, position: np.ndarray, origins: np.ndarray | None = None,
               drone: int = 0, t: float = 0.0) -> np.ndarray:
        """Algorithm 1 for one scan: (N,) bool, True where the point was accepted (and stored)."""
        return self._run(points, position, origins, drone, t, check=True)

    def add(self, points: np.ndarray, origins: np.ndarray | None = None, drone: int = 0, t: float = 0.0) -> None:
        """Store points without the novelty test (recovery from the store: they passed it once)."""
        self._run(points, np.zeros(3), origins, drone, t, check=False)

    def _run(self, points, position, origins, drone, t, check):
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        N = pts.shape[0]
        accepted = np.zeros(N, dtype=bool)
        if N == 0:
            return accepted
        pos = np.ascontiguousarray(position, dtype=np.float64).reshape(3)
        if origins is None:
            org, per_point = pos.astype(np.float32).reshape(1, 3), False
        else:
            org = np.ascontiguousarray(origins, dtype=np.float32)
            per_point = org.ndim == 2 and org.shape[0] == N and N != 1
            org = org.reshape(-1, 3)
            if not per_point and org.shape[0] != 1:
                raise ValueError(f"origins must be (3,) or (N, 3) with N={N}, got {org.shape}")
        if self._n + N > MAX_POINTS:
            raise ValueError(f"a map holds at most {MAX_POINTS} points; split the area into several maps")
        scan_id = self._new_scan(int(drone), float(t))
        i = 0
        first = True
        while i < N:
            if not check and self._n + (N - i) > self._P.shape[0]:
                self._grow_points(self._n + N - i)  # a bulk add stores every point: exactly what it needs
            elif not first and self._n >= self._P.shape[0]:
                self._grow_points(self._n + 1)  # by ×1.25: the kernel stops again when full
            first = False
            limit = int(_MAX_LOAD * self._heads.shape[0])
            if self._ncells >= limit:
                self._grow_table()
                limit = int(_MAX_LOAD * self._heads.shape[0])
            i, self._n, self._ncells = _insert(
                pts, org, per_point, pos, self.max_range, check, self.delta, self._inv, i, accepted,
                self._P, self._O, self._S, self._next, self._heads, np.int64(self._heads.shape[0] - 1),
                self._n, self._ncells, limit, self._P.shape[0], np.uint32(scan_id), self._occ)
        return accepted

    def move(self, index: np.ndarray, points: np.ndarray, origins: np.ndarray) -> None:
        """Give stored points new positions and sensor origins (a trajectory correction re-places a drone's
        points), then rebuild the index over every point: later scans are tested against where the points are
        now. Drone, capture time and insertion order stay; two points may now lie closer than δ (both stay)."""
        index = np.asarray(index, np.int64)
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        org = np.asarray(origins, np.float32).reshape(-1, 3)
        if not (len(index) == len(pts) == len(org)):
            raise ValueError(f"move: {len(index)} indices, {len(pts)} points, {len(org)} origins")
        if len(index) and (index.min() < 0 or index.max() >= self._n):
            raise ValueError(f"move: indices must lie in [0, {self._n})")
        if not np.isfinite(pts).all():
            raise ValueError("move: non-finite point positions")
        self._P[index] = pts
        self._O[index] = org
        while True:
            self._heads.fill(_EMPTY)
            limit = int(_MAX_LOAD * self._heads.shape[0])
            done, cells = _relink(self._P, self._next, self._heads, self._inv, np.int64(self._heads.shape[0] - 1),
                                  self._n, limit)
            if done == self._n:
                self._ncells = cells
                self._occ = np.zeros(self._heads.shape[0] // _SLOTS_PER_WORD, np.uint64)
                _occ_fill(self._occ, self._heads, self._P, self._inv)
                return
            self._heads = np.full(self._heads.shape[0] * 2, _EMPTY, np.int32)

    def within(self, position: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the stored points within ``radius`` of ``position`` (the points E_t of the maps):
        from the cells around it when they are fewer than the points, else by a scan of all points."""
        pos = np.ascontiguousarray(position, dtype=np.float64).reshape(3)
        box_cells = (2.0 * radius / self.cell + 2.0) ** 3
        if box_cells < self._n:
            out = np.empty(self._n, np.int64)
            k = _gather(self._heads, self._P, self._next, self._inv, np.int64(self._heads.shape[0] - 1), pos,
                        float(radius), out)
            return np.sort(out[:k])
        d = self.points.astype(np.float64) - pos
        return np.flatnonzero(np.einsum("ij,ij->i", d, d) <= radius * radius)

    def copy(self) -> "NoveltyMap":
        """An independent copy (arrays trimmed to what is used, plus the usual growth slack later)."""
        new = NoveltyMap.__new__(NoveltyMap)
        new.__dict__.update(self.__dict__)
        for name in ("_P", "_O", "_S", "_next", "_heads", "_occ", "_scan_t", "_scan_drone"):
            setattr(new, name, getattr(self, name).copy())
        return new

    def reset(self) -> None:
        """Empty the map (keeps the allocated arrays for the next episode)."""
        self._heads.fill(_EMPTY)
        self._occ.fill(0)
        self._n = 0
        self._ncells = 0
        self._nscans = 0

    def __len__(self) -> int:
        return self._n

    @property
    def points(self) -> np.ndarray:
        """(M, 3) float32 world positions of every stored point, in insertion order (a view)."""
        return self._P[: self._n]

    @property
    def origins(self) -> np.ndarray:
        """(M, 3) float32 sensor origin each point was seen from (a view)."""
        return self._O[: self._n]

    @property
    def drones(self) -> np.ndarray:
        """(M,) int32 drone index of each point."""
        return self._scan_drone[self._S[: self._n]]

    @property
    def times(self) -> np.ndarray:
        """(M,) float64 capture time of each point's scan."""
        return self._scan_t[self._S[: self._n]]

    @property
    def cells(self) -> int:
        return self._ncells

    @property
    def nbytes(self) -> int:
        """Bytes allocated for the points and the index (slack of the growable arrays included)."""
        return int(self._P.nbytes + self._O.nbytes + self._S.nbytes + self._next.nbytes + self._heads.nbytes
                   + self._occ.nbytes
                   + self._scan_t.nbytes + self._scan_drone.nbytes)
