"""``aerotwin/DroneLidar-v0``: the sim in-process plus the processor's exploration core.

One step: fly the action, scan, place the scan in the world with the measured pose, run the
processor's :class:`~aerotwin.core.exploration.ExplorationCore` (novelty filter, Eq. 1 reward,
Eqs. 2–7 maps — that code is the processor's; this file only calls it).

Observations (``observation=``):

- ``"paper"`` — the reference configuration, the paper's state (Section 4.1): the density and
  closeness maps, and the drone's position (scaled to [-1, 1] by the area bounds) with the collision
  flag (``state``, 4 values).
- ``"explorer"`` (default) — the paper's maps plus what an explorer needs beyond the paper:
  ``topdown``, the drone-centred coverage/occupancy view of :mod:`aerotwin.core.coverage` (uint8,
  channel-first (5, 48, 48)), and a longer ``state``: position, collision flag, the heading (one-hot
  of the last action; the drone never yaws, so its motion is its heading), the distance to each of
  the six bounds (min(1, d / C_range) scaled to [-1, 1]) and the episode's elapsed fraction
  (2·t/max_steps − 1).

The maps are ``(n·m,)`` vectors by default (azimuth-major: index i·m + j is cell (i, j)) — the one
shape both gymnasium's and Stable-Baselines3's checkers accept silently for a float map (SB3 warns
on a 2-D Box, and on a 3-D one smaller than 36 × 36); ``flatten_maps=False`` gives the bus
contract's (n, m).

Safety (beyond the paper): ``info["action_mask"]`` is :class:`aerotwin.core.safety.ActionShield`'s
mask over this env's actions from the closeness map, the bounds, the drone's obstacle rangers
(:mod:`aerotwin.core.rangers`) and (explorer observation) the obstacle memory of the coverage map (True =
allowed); the roof rule (``roof_radius``, ``blind_descent``, ``blind_above``) stands in for the downward
ranger only on a drone built without rangers (``rangers=False``). Also
``action_masks()``; with ``shield=True`` a masked action is replaced by hover (``info["shielded"]``).

A collision ends the episode by default (docs/design.md §4.4); ``max_steps`` truncates it.
"""

from __future__ import annotations

import dataclasses
import logging

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aerotwin.core.coverage import CHANNELS, CoverageMap, CoverageParams, state_tail
from aerotwin.core.exploration import ExplorationCore, ExplorationParams
from aerotwin.core.safety import ActionShield, SafetyParams
from aerotwin.core.scenario import SCENARIO

from .drone import ALTITUDE_LOCK_ACTIONS, HOVER
from .simulator import make_simulator

log = logging.getLogger(__name__)

_PARAM_NAMES = {f.name for f in dataclasses.fields(ExplorationParams)}


class DroneLidarEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, city_seed: int = SCENARIO.city_seed, lidar: str = SCENARIO.lidar, noise: str = SCENARIO.noise,
                 altitude_lock: bool = False, max_steps: int = SCENARIO.max_steps, city_file: str = "",
                 city_size: float = SCENARIO.city_size, c_step: float = SCENARIO.c_step, radius: float = SCENARIO.radius, end_on_collision: bool = True, reward_scale: float = 1.0,
                 flatten_maps: bool = True, observation: str = "explorer", shield: bool = False,
                 safety_margin: float = SafetyParams.margin,
                 descend_known_free: bool = SafetyParams.descend_known_free,
                 roof_radius: float = SafetyParams.roof_radius, blind_descent: bool = SafetyParams.blind_descent,
                 blind_above: float = SafetyParams.blind_above, rangers: bool = True,
                 render_mode: str | None = None,
                 **params):
        unknown = set(params) - _PARAM_NAMES
        if unknown:
            raise TypeError(f"unknown DroneLidarEnv arguments {sorted(unknown)}; ExplorationParams has {sorted(_PARAM_NAMES)}")
        self.sim = make_simulator(city_seed, city_file, city_size, lidar, noise, c_step=c_step, radius=radius,
                                  altitude_lock=altitude_lock, rangers=rangers)
        self.params = ExplorationParams(**params)
        self.core = ExplorationCore(self.params)
        self.max_steps, self.end_on_collision, self.reward_scale = int(max_steps), end_on_collision, reward_scale
        self.altitude_lock = altitude_lock
        self.render_mode = render_mode
        b = self.sim.city.bounds
        self._center, self._half = (b[:3] + b[3:]) / 2.0, (b[3:] - b[:3]) / 2.0
        n, m = self.params.n, self.params.m
        if observation not in ("explorer", "paper"):
            raise ValueError(f"observation must be 'explorer' or 'paper', got {observation!r}")
        self.observation, self.shield = observation, bool(shield)
        self.actions = ALTITUDE_LOCK_ACTIONS if altitude_lock else tuple(range(7))
        self.n_actions = len(self.actions)
        self._map_shape = (n * m,) if flatten_maps else (n, m)
        spaces_ = {"density": spaces.Box(0.0, 1.0, self._map_shape, np.float32),
                   "closeness": spaces.Box(0.0, 1.0, self._map_shape, np.float32)}
        self._shield = ActionShield(SafetyParams(radius=radius, margin=safety_margin, c_step=c_step,
                                                 c_range=self.params.c_range, descend_known_free=descend_known_free,
                                                 roof_radius=roof_radius, blind_descent=blind_descent,
                                                 blind_above=blind_above),
                                    n, m)
        self.coverage = None
        if observation == "explorer":
            self.coverage = CoverageMap(b, CoverageParams())
            s = self.coverage.params.size
            spaces_["topdown"] = spaces.Box(0, 255, (len(CHANNELS), s, s), np.uint8)
            spaces_["state"] = spaces.Box(-1.0, 1.0, (4 + self.n_actions + 7,), np.float32)
        else:
            spaces_["state"] = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = spaces.Dict(spaces_)
        self.action_space = spaces.Discrete(self.n_actions)
        self._last_action = None
        self._mask = np.ones(self.n_actions, bool)
        self._steps = 0

    # -- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset()
        if self.coverage is not None:
            self.coverage.reset()
        self._last_action = None
        start = None if not options else options.get("start")
        frame = self.sim.reset(seed=int(self.np_random.integers(2**63 - 1)), start=start)
        self._steps = 0
        obs, res = self._process(frame)
        return obs, self._info(res, frame)

    def step(self, action):
        a = int(action)
        if not 0 <= a < self.n_actions:  # Discrete(n_actions).contains, without its per-call overhead
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        shielded = self.shield and not self._mask[a]
        if shielded:
            a = self.actions.index(HOVER)
        _, frame = self.sim.step(self.actions[a])
        self._steps += 1
        self._last_action = a
        obs, res = self._process(frame)
        terminated = bool(frame.collision and self.end_on_collision)
        truncated = bool(self._steps >= self.max_steps and not terminated)
        info = self._info(res, frame)
        info["shielded"] = bool(shielded)
        return obs, float(res.reward) * self.reward_scale, terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        """The current observation's mask over this env's actions (sb3-contrib's MaskablePPO name)."""
        return self._mask.copy()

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
        x = frame.measured_position
        if self.coverage is not None:
            # float32, as the map stores them and map/points carries them: the bus view is the same
            self.coverage.add(np.asarray(pts, np.float32)[res.accepted], np.asarray(origin, np.float32))
            self.coverage.visit(x)
        self._mask = self._shield.mask(res.closeness, x, self.sim.city.bounds, self.actions, self.coverage,
                                       frame.ranges)
        state = np.empty(self.observation_space["state"].shape, np.float32)
        state[:3] = np.minimum(np.maximum((x - self._center) / self._half, -1.0), 1.0)
        state[3] = float(frame.collision)
        obs = {"density": res.density.astype(np.float32, copy=False).reshape(self._map_shape),
               "closeness": res.closeness.astype(np.float32, copy=False).reshape(self._map_shape)}
        if self.coverage is not None:
            obs["topdown"] = self.coverage.egocentric(x)
            state[4:] = state_tail(x, self.sim.city.bounds, self._last_action, self.n_actions,
                                            self._steps, self.max_steps, self.params.c_range)
        obs["state"] = state
        return obs, res

    def _info(self, res, frame) -> dict:
        return {"new_points": int(res.new_points), "collision": bool(frame.collision),
                "position": frame.truth_pose[:3].copy(), "scan_points": int(len(frame.points)),
                "action_mask": self._mask.copy()}

