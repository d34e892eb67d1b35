"""``aerotwin/DroneLidar-v0``: the sim in-process plus the processor's exploration core.

One step: fly the action, scan, place the scan in the world with the measured pose, run the
processor's :class:`~aerotwin.core.exploration.ExplorationCore` (novelty filter, Eq. 1 reward,
Eqs. 2–7 maps — that code is the processor's; this file only calls it). The observation is the
paper's state (Section 4.1): the density and closeness maps, and the drone's position (scaled to
[-1, 1] by the area bounds) with the collision flag.

A collision ends the episode by default (DESIGN.md §4.4); ``max_steps`` truncates it.
"""

from __future__ import annotations

import dataclasses
import logging

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aerotwin.core.exploration import ExplorationCore, ExplorationParams
from aerotwin.core.scenario import SCENARIO

from .drone import ALTITUDE_LOCK_ACTIONS
from .simulator import make_simulator

log = logging.getLogger(__name__)

_PARAM_NAMES = {f.name for f in dataclasses.fields(ExplorationParams)}


class DroneLidarEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, city_seed: int = SCENARIO.city_seed, lidar: str = SCENARIO.lidar, noise: str = SCENARIO.noise,
                 altitude_lock: bool = False, max_steps: int = SCENARIO.max_steps, city_file: str = "",
                 city_size: float = SCENARIO.city_size, c_step: float = SCENARIO.c_step, radius: float = SCENARIO.radius, end_on_collision: bool = True, reward_scale: float = 1.0,
                 flatten_maps: bool = False, render_mode: str | None = None, **params):
        unknown = set(params) - _PARAM_NAMES
        if unknown:
            raise TypeError(f"unknown DroneLidarEnv arguments {sorted(unknown)}; ExplorationParams has {sorted(_PARAM_NAMES)}")
        self.sim = make_simulator(city_seed, city_file, city_size, lidar, noise, c_step=c_step, radius=radius,
                                  altitude_lock=altitude_lock)
        self.params = ExplorationParams(**params)
        self.core = ExplorationCore(self.params)
        self.max_steps, self.end_on_collision, self.reward_scale = int(max_steps), end_on_collision, reward_scale
        self.altitude_lock = altitude_lock
        self.render_mode = render_mode
        b = self.sim.city.bounds
        self._center, self._half = (b[:3] + b[3:]) / 2.0, (b[3:] - b[:3]) / 2.0
        n, m = self.params.n, self.params.m
        # (n, m) is the contract; flatten_maps gives (n·m,) vectors, the only shape SB3's checker accepts
        # silently for a float map (it warns on any 2-D Box, advising to flatten).
        self._map_shape = (n * m,) if flatten_maps else (n, m)
        self.observation_space = spaces.Dict({
            "density": spaces.Box(0.0, 1.0, self._map_shape, np.float32),
            "closeness": spaces.Box(0.0, 1.0, self._map_shape, np.float32),
            "state": spaces.Box(-1.0, 1.0, (4,), np.float32),
        })
        self.action_space = spaces.Discrete(5 if altitude_lock else 7)
        self._steps = 0

    # -- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset()
        start = None if not options else options.get("start")
        frame = self.sim.reset(seed=int(self.np_random.integers(2**63 - 1)), start=start)
        self._steps = 0
        obs, res = self._process(frame)
        return obs, self._info(res, frame)

    def step(self, action):
        a = int(action)
        if not self.action_space.contains(a):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        _, frame = self.sim.step(ALTITUDE_LOCK_ACTIONS[a] if self.altitude_lock else a)
        self._steps += 1
        obs, res = self._process(frame)
        terminated = bool(frame.collision and self.end_on_collision)
        truncated = bool(self._steps >= self.max_steps and not terminated)
        return obs, float(res.reward) * self.reward_scale, terminated, truncated, self._info(res, frame)

    def close(self) -> None:
        self.sim.close()

    # -- coverage metrics
    def city_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth: (vertices (V, 3) float64, triangles (T, 3) int32), world ENU."""
        return self.sim.city.vertices.copy(), self.sim.city.triangles.copy()

    def map_points(self) -> np.ndarray:
        """(M, 3) float32: the novelty map's points (this episode's)."""
        return self.core.map_points()

    # -- internals
    def _process(self, frame):
        pts, origin = self.sim.world_points(frame)
        res = self.core.step(pts, frame.measured_position, frame.collision, sensor_origin=origin)
        state = np.empty(4, np.float32)
        state[:3] = np.clip((frame.measured_position - self._center) / self._half, -1.0, 1.0)
        state[3] = float(frame.collision)
        obs = {"density": res.density.astype(np.float32, copy=False).reshape(self._map_shape),
               "closeness": res.closeness.astype(np.float32, copy=False).reshape(self._map_shape), "state": state}
        return obs, res

    def _info(self, res, frame) -> dict:
        return {"new_points": int(res.new_points), "collision": bool(frame.collision),
                "position": frame.truth_pose[:3].copy(), "scan_points": int(len(frame.points))}
