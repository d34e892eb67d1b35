"""Position smoothing (docs/design.md §4.6, the paper's 3.4.1): a linear Kalman filter per drone, run over
whole telemetry blocks at once.

State [x, y, z, vx, vy, vz] with a constant-velocity model per axis driven by white acceleration
noise of spectral density q (m²/s³); the filter runs at the telemetry's own rate, one predict/update
per sample, with the time step taken from the sample times. Measured are the position (GNSS x/y,
barometer z) and, when ``use_velocity``, the velocity (GNSS Doppler), each with its own σ. Exactly
filterpy's ``KalmanFilter`` with ``predict(F, Q)`` and ``update(z)`` (Joseph-form covariance update):
``tests/test_loop.py`` runs filterpy beside it and asks for equality to 1e-9, sample for sample.

Why it is fast: every matrix of the model (F, Q, H, R, the initial P) is block-diagonal over the three
axes, so P stays block-diagonal and the 6-state filter is three independent 2-state filters
([p, v] per axis) — the same numbers with 2×2 algebra written out. A block of K samples goes through
one numba kernel (:func:`_run_block`), no Python per sample; the kernel stops at the first sample
that is out of order or a jump, and only that sample takes the Python path below.

Each scan is placed with the pose at its capture time: the filtered positions (and the measured
attitudes, yaw unwrapped) of the two telemetry samples around it, linearly interpolated; a scan a
little newer than the latest telemetry is extrapolated with the filtered velocity.

Bad telemetry (docs/design.md §3.3) never corrupts the filter. A sample not newer than the previous one
(``out_of_order``) or farther than ``jump_m`` from the prediction (``jump``) is held aside, and
decided by what comes next: a good sample after it makes it a stray (reported by
:meth:`PoseTracker.take_strays`, to be counted as bad input); ``relocate_after`` held samples that
run forward in time and agree with each other, or a scan that starts a new episode
(:meth:`PoseTracker.restart_from_held`), make it a real restart — a sim episode restarts its clock
at 0 at a new start, a GNSS receiver re-acquires — and the track restarts there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass
class KalmanParams:
    sigma_xy: float = 2.1
    """measured horizontal σ per axis, m (u-blox M8 GPS: 2.5 m CEP / 1.1774)."""
    sigma_z: float = 0.5
    """measured vertical σ, m (barometer hold accuracy of a DJI M100)."""
    sigma_v: float = 0.1
    """measured velocity σ, m/s (GNSS Doppler velocity, 0.05 m/s datasheet ×2 for margin)."""
    accel_q: float = 2.0
    """white-acceleration spectral density, m²/s³ (a small drone changes speed by ~1–2 m/s² at most)."""
    use_velocity: bool = True
    """fuse the telemetry's velocity (it pins the track far better than position alone)."""
    jump_m: float = 25.0
    """a sample this far from the prediction is a glitch (≈ 12 σ of consumer GPS)."""
    relocate_after: int = 5
    """this many consecutive mutually consistent 'jumps' are a real relocation (25 ms at 200 Hz)."""
    history_s: float = 10.0
    """how far back scans can be placed (scans arrive within ~0.1 s of their capture)."""
    max_extrapolation_s: float = 0.5
    """how far past the latest telemetry a scan may be placed with the filtered velocity."""


def _unwrap_to(ref: float, a: float) -> float:
    return ref + (a - ref + np.pi) % (2 * np.pi) - np.pi


@nb.njit(cache=True)
def _run_block(times, z_pos, z_vel, x, P, last_t, jump2, q, r_pos, r_vel, use_vel, out_x):
    """Filter samples 0.. of a block in place (x: (3, 2) [p, v] per axis, P: (3, 2, 2)); write each
    sample's filtered state to ``out_x`` (K, 6). Stop before the first sample that is not newer than
    ``last_t`` or whose position is more than sqrt(jump2) from the prediction; return how many were
    filtered. predict: x = F x, P = F P Fᵀ + Q; update: K = P Hᵀ S⁻¹, x += K (z − H x),
    P = (I − K H) P (I − K H)ᵀ + K R Kᵀ (filterpy's forms, per axis)."""
    n = times.shape[0]
    for k in range(n):
        t = times[k]
        if not t > last_t:
            return k
        dt = t - last_t
        d2 = 0.0
        for i in range(3):
            d = z_pos[k, i] - (x[i, 0] + x[i, 1] * dt)
            d2 += d * d
        if d2 > jump2:
            return k
        for i in range(3):
            # predict
            p0 = x[i, 0] + dt * x[i, 1]
            v0 = x[i, 1]
            a, b, c = P[i, 0, 0], P[i, 0, 1], P[i, 1, 1]
            a1 = a + dt * b + dt * (b + dt * c) + q * dt ** 3 / 3.0
            b1 = b + dt * c + q * dt ** 2 / 2.0
            c1 = c + q * dt
            rp = r_pos[i]
            if use_vel:
                rv = r_vel
                s00, s01, s11 = a1 + rp, b1, c1 + rv
                det = s00 * s11 - s01 * s01
                i00, i01, i11 = s11 / det, -s01 / det, s00 / det
                k00 = a1 * i00 + b1 * i01
                k01 = a1 * i01 + b1 * i11
                k10 = b1 * i00 + c1 * i01
                k11 = b1 * i01 + c1 * i11
                y0 = z_pos[k, i] - p0
                y1 = z_vel[k, i] - v0
                x[i, 0] = p0 + k00 * y0 + k01 * y1
                x[i, 1] = v0 + k10 * y0 + k11 * y1
                # J = I - K; P = J P1 Jᵀ + K R Kᵀ
                j00, j01, j10, j11 = 1.0 - k00, -k01, -k10, 1.0 - k11
                m00 = j00 * a1 + j01 * b1
                m01 = j00 * b1 + j01 * c1
                m10 = j10 * a1 + j11 * b1
                m11 = j10 * b1 + j11 * c1
                n00 = m00 * j00 + m01 * j01 + k00 * rp * k00 + k01 * rv * k01
                n01 = m00 * j10 + m01 * j11 + k00 * rp * k10 + k01 * rv * k11
                n11 = m10 * j10 + m11 * j11 + k10 * rp * k10 + k11 * rv * k11
            else:
                s = a1 + rp
                k0 = a1 / s
                k1 = b1 / s
                y0 = z_pos[k, i] - p0
                x[i, 0] = p0 + k0 * y0
                x[i, 1] = v0 + k1 * y0
                # J = I - K H with H = [1, 0]: [[1 - k0, 0], [-k1, 1]]
                j00, j10 = 1.0 - k0, -k1
                m00 = j00 * a1
                m01 = j00 * b1
                m10 = j10 * a1 + b1
                m11 = j10 * b1 + c1
                n00 = m00 * j00 + k0 * rp * k0
                n01 = m00 * j10 + m01 + k0 * rp * k1
                n11 = m10 * j10 + m11 + k1 * rp * k1
            P[i, 0, 0] = n00
            P[i, 0, 1] = n01
            P[i, 1, 0] = n01
            P[i, 1, 1] = n11
            out_x[k, i] = x[i, 0]
            out_x[k, 3 + i] = x[i, 1]
        last_t = t
    return n


class PoseTracker:
    """One drone's Kalman filter and its recent filtered poses."""

    def __init__(self, params: KalmanParams | None = None):
        self.p = params if params is not None else KalmanParams()
        self.x: np.ndarray | None = None  # (3, 2): [position, velocity] per axis; None until the first sample
        self.P = np.zeros((3, 2, 2))
        p = self.p
        self._r_pos = np.array([p.sigma_xy ** 2, p.sigma_xy ** 2, p.sigma_z ** 2])
        self._buf = np.empty((1024, 10))  # rows: t, filtered position, filtered velocity, attitude
        self._n = 0
        self.held: list[tuple] = []  # (t, position, attitude, velocity, reason) kept aside
        self._strays: list[tuple] = []
        self.last_t: float | None = None
        self.accepted = np.zeros(0, bool)
        """Which samples of the last :meth:`update_block` went into the filter (the others were held)."""

    # ------------------------------------------------------------------ filter
    def _init(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        p = self.p
        self.x = np.column_stack([position, velocity if p.use_velocity else np.zeros(3)]).astype(np.float64)
        self.P = np.zeros((3, 2, 2))
        self.P[:, 0, 0] = self._r_pos
        self.P[:, 1, 1] = p.sigma_v ** 2 if p.use_velocity else 25.0
        self._n = 0

    def update(self, t: float, position, attitude, velocity) -> str:
        """Feed one telemetry sample: see :meth:`update_block`."""
        return self.update_block(np.array([t], np.float64), np.asarray(position, np.float64).reshape(1, 3),
                                 np.asarray(attitude, np.float64).reshape(1, 3),
                                 np.asarray(velocity, np.float64).reshape(1, 3))

    def update_block(self, times: np.ndarray, position: np.ndarray, attitude: np.ndarray,
                     velocity: np.ndarray) -> str:
        """Feed a block of K samples (times (K,), the rest (K, 3)), in order. Returns the status of its
        last sample: 'ok', 'init', 'relocated' (the track restarted on held samples) or 'held' (out of
        order, or a jump: kept aside until it proves a stray or a restart)."""
        times = np.asarray(times, np.float64)
        position = np.asarray(position, np.float64)
        velocity = np.asarray(velocity, np.float64)
        attitude = np.asarray(attitude, np.float64)
        n = len(times)
        accepted = np.zeros(n, bool)
        out = np.empty((n, 6))
        status, i, p = "ok", 0, self.p
        while i < n:
            if self.x is None:  # the first sample starts the track
                self._init(times[i], position[i], velocity[i])
                self.last_t = float(times[i])
                out[i, :3], out[i, 3:] = self.x[:, 0], self.x[:, 1]
                self._append(times[i:i + 1], out[i:i + 1], attitude[i:i + 1])
                accepted[i], status, i = True, "init", i + 1
                continue
            done = _run_block(times[i:], position[i:], velocity[i:], self.x, self.P, self.last_t, p.jump_m ** 2,
                              p.accel_q, self._r_pos, p.sigma_v ** 2, p.use_velocity, out[i:])
            if done:
                if self.held:  # a good sample after them: they were strays
                    self._strays += [(h[0], h[4], h[1]) for h in self.held]
                    self.held = []
                self._append(times[i:i + done], out[i:i + done], attitude[i:i + done])
                self.last_t = float(times[i + done - 1])
                accepted[i:i + done] = True
                status, i = "ok", i + done
                if i >= n:
                    break
            # sample i is out of order or a jump: held aside, decided by what follows
            reason = "out_of_order" if not times[i] > self.last_t else "jump"
            self.held.append((float(times[i]), position[i].copy(), attitude[i].copy(), velocity[i].copy(), reason))
            status, i = "held", i + 1
            if self._held_is_a_track(p.relocate_after):
                self.restart_from_held()
                status = "relocated"
        self.accepted = accepted
        return status

    def _held_is_a_track(self, k: int) -> bool:
        """The last k held samples run forward in time and stay together: a real new track."""
        if len(self.held) < k:
            return False
        last = self.held[-k:]
        return all(b[0] > a[0] and np.linalg.norm(b[1] - a[1]) <= self.p.jump_m for a, b in zip(last, last[1:]))

    def restart_from_held(self, until: float | None = None) -> bool:
        """Restart the track on the held samples (a new episode's clock and start, a relocation):
        the samples after the last break in time order, up to ``until``. False if none is held."""
        cand = [h for h in self.held if until is None or h[0] <= until + self.p.max_extrapolation_s]
        if not cand:
            return False
        k = len(cand) - 1  # the newest run of samples that go forward in time
        while k > 0 and cand[k - 1][0] < cand[k][0]:
            k -= 1
        run = cand[k:]
        self._strays += [(h[0], h[4], h[1]) for h in cand[:k]]
        self.held = []
        self.x = None
        self._n = 0
        self.update_block(np.array([h[0] for h in run]), np.array([h[1] for h in run]),
                          np.array([h[2] for h in run]), np.array([h[3] for h in run]))
        return True

    def take_strays(self) -> list[tuple[float, str, np.ndarray]]:
        """Held samples that turned out to be bad input: (t, 'out_of_order' | 'jump', position)."""
        out, self._strays = self._strays, []
        return out

    def _append(self, t: np.ndarray, state: np.ndarray, att: np.ndarray) -> None:
        """Append filtered rows (times (n,), states (n, 6): position, velocity; attitudes (n, 3)), the yaw
        unwrapped to run on from the previous row."""
        m = len(t)
        att = np.array(att, np.float64)
        if self._n:  # each yaw within π of the one before it (what _unwrap_to does, for the whole block)
            att[:, 2] = np.unwrap(np.concatenate([[self._buf[self._n - 1, 9]], att[:, 2]]))[1:]
        elif m > 1:
            att[:, 2] = np.unwrap(att[:, 2])
        if self._n + m > self._buf.shape[0]:  # full: drop what is older than the history, or grow
            keep = self._buf[: self._n, 0] >= t[-1] - self.p.history_s
            kept = self._buf[: self._n][keep]
            size = self._buf.shape[0]
            while len(kept) + m > size // 2:
                size *= 2
            buf = np.empty((size, 10)) if size != self._buf.shape[0] else self._buf
            buf[: len(kept)] = kept
            self._buf, self._n = buf, len(kept)
        rows = self._buf[self._n: self._n + m]
        rows[:, 0] = t
        rows[:, 1:7] = state
        rows[:, 7:10] = att
        self._n += m

    @property
    def _t(self) -> np.ndarray:
        return self._buf[: self._n, 0]

    @property
    def _pos(self) -> np.ndarray:
        return self._buf[: self._n, 1:4]

    @property
    def _vel(self) -> np.ndarray:
        return self._buf[: self._n, 4:7]

    @property
    def _att(self) -> np.ndarray:
        return self._buf[: self._n, 7:10]

    # ------------------------------------------------------------------ poses
    @property
    def position(self) -> np.ndarray | None:
        return None if self.x is None else self.x[:, 0].copy()

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | str:
        """(position, attitude) at time t, or the reason it cannot be given."""
        if len(self._t) == 0:
            return "no telemetry yet"
        ts = self._t
        if t > ts[-1]:
            ahead = t - ts[-1]
            if ahead > self.p.max_extrapolation_s:
                return f"capture time {t:.3f} is {ahead:.3f} s past the latest telemetry"
            return self._pos[-1] + self._vel[-1] * ahead, self._att[-1].copy()
        if t < ts[0]:
            return f"capture time {t:.3f} is older than the pose history (from {ts[0]:.3f})"
        k = int(np.searchsorted(ts, t, side="right"))
        if k >= len(ts):
            return self._pos[-1].copy(), self._att[-1].copy()
        k0 = max(k - 1, 0)
        t0, t1 = ts[k0], ts[k]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        pos = (1 - w) * self._pos[k0] + w * self._pos[k]
        att = (1 - w) * self._att[k0] + w * self._att[k]
        return pos, att


def filter_track(times: np.ndarray, positions: np.ndarray, velocities: np.ndarray,
                 params: KalmanParams | None = None) -> np.ndarray:
    """Filter a whole track offline (tests, tools): (T, 3) filtered positions at the sample times (a
    held sample gets the filtered position before it)."""
    tr = PoseTracker(params)
    times = np.asarray(times, np.float64)
    tr.update_block(times, positions, np.zeros((len(times), 3)), velocities)
    acc = tr.accepted
    rows = tr._buf[: tr._n]
    t_rows = rows[:, 0]
    # the newest filtered row at or before each sample, in arrival order
    idx = np.maximum.accumulate(np.where(acc, np.arange(len(times)), 0))
    k = np.searchsorted(t_rows, times[idx], side="right") - 1
    return rows[np.clip(k, 0, len(rows) - 1), 1:4].copy()
