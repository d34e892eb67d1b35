"""The drone: the discrete action model (docs/design.md §4.4), collisions with the city and the area
bounds, collision-free start poses, and the motion between steps sampled for telemetry.

Actions move the drone by C_step along a world axis (+x, -x, +y, -y, +z, -z) or hover, the ids of
``bus_schema.ACTIONS``. With the altitude lock the environment offers five actions (±x, ±y, hover);
a ±z command that still arrives is held at the locked altitude (it hovers).

A step lasts C_step / speed seconds of sim time. The drone follows a smooth-step profile
s(τ) = 3τ² − 2τ³ (zero velocity at both ends, as a position-controlled multirotor stopping at each
waypoint). The swept sphere of radius ``radius`` is checked at spacing radius/2 along the segment;
at the first sample that touches the city or leaves the bounds the move stops at the last free
sample and the step is a collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aerotwin.bus_schema import ACTIONS
from aerotwin.core.scenario import SCENARIO

from .city import BulletScene

ACTION_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0]], float)
assert len(ACTION_DIRECTIONS) == len(ACTIONS)
HOVER = ACTIONS.index("hover")
ALTITUDE_LOCK_ACTIONS = (0, 1, 2, 3, HOVER)
"""With the altitude lock, Discrete(5) index k means action id ALTITUDE_LOCK_ACTIONS[k]."""


@dataclass(frozen=True)
class DroneParams:
    c_step: float = SCENARIO.c_step
    radius: float = SCENARIO.radius
    speed: float = 4.0
    telemetry_hz: float = 200.0
    start_clearance: float = 1.5
    start_altitude: tuple = (4.0, 25.0)


@dataclass
class Motion:
    """One step's motion: telemetry sample times and true states, excluding the start, including the end."""

    t: np.ndarray  # (K,)
    position: np.ndarray  # (K, 3)
    velocity: np.ndarray  # (K, 3)
    collision: bool
    out_of_bounds: bool


class Drone:
    def __init__(self, scene: BulletScene, bounds: np.ndarray, params: DroneParams = DroneParams(),
                 altitude_lock: bool = False):
        self.scene, self.bounds, self.params, self.altitude_lock = scene, np.asarray(bounds, float), params, altitude_lock
        self.position = np.zeros(3)
        self.attitude = np.zeros(3)  # roll, pitch, yaw: level flight, heading east
        self.t = 0.0
        # the motion profile of a step, the same every step: telemetry sample fractions τ, s(τ) and ds/dt
        duration = params.c_step / params.speed
        k = max(1, int(round(duration * params.telemetry_hz)))
        tau = np.arange(1, k + 1) / k
        self._duration, self._tau = duration, tau
        self._s, self._ds = 3 * tau**2 - 2 * tau**3, 6 * tau * (1 - tau) / duration
        n = max(1, int(np.ceil(params.c_step / (0.5 * params.radius))))
        self._samples = np.arange(1, n + 1) / n  # the swept sphere's samples along a move, start excluded

    # -- geometry
    def in_bounds(self, x: np.ndarray, margin: float | None = None) -> bool:
        r = self.params.radius if margin is None else margin
        b = self.bounds
        return (b[0] + r <= x[0] <= b[3] - r) and (b[1] + r <= x[1] <= b[4] - r) and (b[2] + r <= x[2] <= b[5] - r)

    def free(self, x: np.ndarray, radius: float | None = None) -> bool:
        """In bounds and not touching the city."""
        r = self.params.radius if radius is None else radius
        return self.in_bounds(x, r) and not self.scene.sphere_hits(x, r)

    def _inside_or_under(self, x: np.ndarray) -> bool:
        """Something above: inside a building (Bullet's ray casts hit back faces) or under a canopy."""
        top = x.copy()
        top[2] = self.bounds[5] + 1.0
        return self.scene.segment_hit(x, top) is not None

    # -- life cycle
    def reset(self, rng: np.random.Generator, start: np.ndarray | None = None, tries: int = 10_000) -> np.ndarray:
        """A collision-free start (``start`` if given and free, else drawn from ``rng``). Sim time goes on
        across episodes (telemetry consumers never see it run backwards), with a 1 s gap at each new start."""
        self.t = self.t + 1.0 if self.t > 0 else 0.0
        self.attitude = np.zeros(3)
        if start is not None:
            start = np.asarray(start, float)
            if not self.free(start):
                raise ValueError(f"start {start} is not collision-free")
            self.position = start.copy()
            return self.position
        p = self.params
        lo = self.bounds[:3] + p.radius + p.start_clearance
        hi = self.bounds[3:] - p.radius - p.start_clearance
        zlo, zhi = max(lo[2], p.start_altitude[0]), min(hi[2], p.start_altitude[1])
        for _ in range(tries):
            x = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), rng.uniform(zlo, zhi)])
            if self.free(x, p.radius + p.start_clearance) and not self._inside_or_under(x):
                self.position = x
                return x.copy()
        raise RuntimeError(f"no collision-free start found in {tries} tries")

    def step(self, action: int) -> Motion:
        """Fly one action; returns the sampled motion. ``action`` is an id of ``bus_schema.ACTIONS``."""
        if not (0 <= int(action) < len(ACTIONS)):
            raise ValueError(f"action {action!r} is not one of 0..{len(ACTIONS) - 1}")
        p = self.params
        d = ACTION_DIRECTIONS[int(action)].copy()
        if self.altitude_lock:
            d[2] = 0.0
        a = self.position.copy()
        target = a + d * p.c_step
        stop, collision, oob = target, False, False
        if d.any():
            lo, hi = self.bounds[:3] + p.radius, self.bounds[3:] - p.radius
            n = len(self._samples)
            first_out = n
            # the box is convex: a move from inside it to inside it stays in it (1e-9 m clear of its faces, so the
            # samples' rounding cannot cross one)
            inside = (a > lo + 1e-9).all() and (a < hi - 1e-9).all() and (target > lo + 1e-9).all() and \
                (target < hi - 1e-9).all()
            if not inside:
                path = a + np.outer(self._samples, target - a)
                outside = np.flatnonzero(((path < lo) | (path > hi)).any(axis=1))
                first_out = int(outside[0]) if len(outside) else n
            # one sphere around the whole move holds every sample's sphere: when it touches nothing (most moves),
            # no sample does, and one query replaces n
            swept = first_out == n and not self.scene.sphere_hits((a + target) / 2, p.c_step / 2 + p.radius)
            if not swept:
                path = a + np.outer(self._samples, target - a)
                for k in range(n):
                    if k == first_out:
                        collision = oob = True
                    elif self.scene.sphere_hits(path[k], p.radius):
                        collision = True
                    if collision:
                        stop = path[k - 1] if k else a
                        break
        pos = a + np.outer(self._s, stop - a)
        vel = np.outer(self._ds, stop - a)
        t = self.t + self._tau * self._duration
        self.position, self.t = stop.copy(), float(t[-1])
        return Motion(t, pos, vel, collision, oob)
