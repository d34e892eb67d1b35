"""Position smoothing (DESIGN.md §4.6, the paper's 3.4.1): a linear Kalman filter (filterpy) per drone.

State [x, y, z, vx, vy, vz] with a constant-velocity model per axis driven by white acceleration
noise of spectral density q (m²/s³); the filter runs at the telemetry's own rate, one predict/update
per message, with the time step taken from the message times. Measured are the position (GNSS x/y,
barometer z) and, when ``use_velocity``, the velocity (GNSS Doppler), each with its own σ.

Each scan is placed with the pose at its capture time: the filtered positions (and the measured
attitudes, yaw unwrapped) of the two telemetry samples around it, linearly interpolated; a scan a
little newer than the latest telemetry is extrapolated with the filtered velocity.

Bad telemetry (DESIGN.md §3.3) never corrupts the filter. A sample not newer than the previous one
(``out_of_order``) or farther than ``jump_m`` from the prediction (``jump``) is held aside, and
decided by what comes next: a good sample after it makes it a stray (reported by
:meth:`PoseTracker.take_strays`, to be counted as bad input); ``relocate_after`` held samples that
run forward in time and agree with each other, or a scan that starts a new episode
(:meth:`PoseTracker.restart_from_held`), make it a real restart — a sim episode restarts its clock
at 0 at a new start, a GNSS receiver re-acquires — and the track restarts there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter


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


class PoseTracker:
    """One drone's Kalman filter and its recent filtered poses."""

    def __init__(self, params: KalmanParams | None = None):
        self.p = params if params is not None else KalmanParams()
        self.kf: KalmanFilter | None = None
        self._buf = np.empty((1024, 10))  # rows: t, filtered position, filtered velocity, attitude
        self._n = 0
        self.held: list[tuple] = []  # (t, position, attitude, velocity, reason) kept aside
        self._strays: list[tuple] = []
        self.last_t: float | None = None

    # ------------------------------------------------------------------ filter
    def _init(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        p = self.p
        nz = 6 if p.use_velocity else 3
        kf = KalmanFilter(dim_x=6, dim_z=nz)
        kf.x = np.concatenate([position, velocity if p.use_velocity else np.zeros(3)]).reshape(6, 1)
        kf.H = np.eye(nz, 6)
        r = [p.sigma_xy ** 2, p.sigma_xy ** 2, p.sigma_z ** 2] + ([p.sigma_v ** 2] * 3 if p.use_velocity else [])
        kf.R = np.diag(r)
        kf.P = np.diag([p.sigma_xy ** 2, p.sigma_xy ** 2, p.sigma_z ** 2] + [p.sigma_v ** 2 if p.use_velocity else 25.0] * 3)
        self.kf = kf
        self._n = 0

    def _predict(self, dt: float) -> None:
        kf = self.kf
        F = np.eye(6)
        F[0:3, 3:6] = np.eye(3) * dt
        q = self.p.accel_q
        Q = np.zeros((6, 6))
        Q[0:3, 0:3] = np.eye(3) * q * dt ** 3 / 3
        Q[0:3, 3:6] = Q[3:6, 0:3] = np.eye(3) * q * dt ** 2 / 2
        Q[3:6, 3:6] = np.eye(3) * q * dt
        kf.predict(F=F, Q=Q)

    def update(self, t: float, position: np.ndarray, attitude: np.ndarray, velocity: np.ndarray) -> str:
        """Feed one telemetry sample: 'ok', 'init', 'relocated' (the track restarted on held samples) or
        'held' (out of order, or a jump: kept aside until it proves a stray or a restart)."""
        position = np.asarray(position, np.float64).reshape(3)
        velocity = np.asarray(velocity, np.float64).reshape(3)
        attitude = np.asarray(attitude, np.float64).reshape(3)
        if self.kf is None:
            self._init(t, position, velocity)
            self.last_t = float(t)
            self._append(t, self.kf.x[0:3, 0].copy(), self.kf.x[3:6, 0].copy(), attitude)
            return "init"
        if t <= self.last_t:
            reason = "out_of_order"
        else:
            predicted = self.kf.x[0:3, 0] + self.kf.x[3:6, 0] * (t - self.last_t)
            reason = "jump" if np.linalg.norm(position - predicted) > self.p.jump_m else ""
        if reason:
            self.held.append((float(t), position, attitude, velocity, reason))
            if self._held_is_a_track(self.p.relocate_after):
                self.restart_from_held()
                return "relocated"
            return "held"
        self._strays += [(h[0], h[4], h[1]) for h in self.held]  # a good sample after them: they were strays
        self.held = []
        self._predict(t - self.last_t)
        z = np.concatenate([position, velocity]) if self.p.use_velocity else position
        self.kf.update(z.reshape(-1, 1))
        self.last_t = float(t)
        self._append(t, self.kf.x[0:3, 0].copy(), self.kf.x[3:6, 0].copy(), attitude)
        return "ok"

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
        self.kf = None
        self._n = 0
        for t, pos, att, vel, _ in run:
            self.update(t, pos, att, vel)
        return True

    def take_strays(self) -> list[tuple[float, str, np.ndarray]]:
        """Held samples that turned out to be bad input: (t, 'out_of_order' | 'jump', position)."""
        out, self._strays = self._strays, []
        return out

    def _append(self, t, pos, vel, att) -> None:
        n = len(self._t)
        if n:
            att = att.copy()
            att[2] = _unwrap_to(self._att[-1, 2], att[2])
        if self._n == self._buf.shape[0]:  # full: drop what is older than the history, or grow
            keep = self._buf[: self._n, 0] >= t - self.p.history_s
            kept = self._buf[: self._n][keep]
            if len(kept) > self._buf.shape[0] // 2:
                self._buf = np.empty((2 * self._buf.shape[0], 10))
            self._buf[: len(kept)] = kept
            self._n = len(kept)
        self._buf[self._n, 0] = t
        self._buf[self._n, 1:4] = pos
        self._buf[self._n, 4:7] = vel
        self._buf[self._n, 7:10] = att
        self._n += 1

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
        return None if self.kf is None else self.kf.x[0:3, 0].copy()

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
    """Filter a whole track offline (tests, tools): (T, 3) filtered positions at the sample times."""
    tr = PoseTracker(params)
    out = np.empty((len(times), 3))
    for k, (t, x, v) in enumerate(zip(times, positions, velocities)):
        tr.update(float(t), x, np.zeros(3), v)
        out[k] = tr.position
    return out
