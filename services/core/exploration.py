"""The RL core of the LiDAR processing unit: novelty filter, reward and observation maps per step.

The sim's gymnasium environment calls it in-process; the processor node calls it for each scan.

    core = ExplorationCore(ExplorationParams())
    res = core.step(points_world, position, collision)
    res.reward, res.new_points, res.density, res.closeness

r_t = Σ_{p ∈ V_t} R(p) + C_col · 1_S(x_t)   (Eq. 10), with R from Eq. 1 and V_t from Algorithm 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .novelty import NoveltyMap
from .exploration_params import ExplorationParams
from .observation import c_max, information_gain, maps_from_projection, project


@dataclass
class StepResult:
    reward: float
    new_points: int
    accepted: np.ndarray
    """(N,) bool over the input points."""
    density: np.ndarray | None
    """(n, m) float32 in [0, 1]; None when the step was asked not to observe."""
    closeness: np.ndarray | None
    """(n, m) float32 in [0, 1]; None when the step was asked not to observe."""


class ExplorationCore:
    """One map O_t (an episode's, or a fleet's) and the step function over it."""

    def __init__(self, params: ExplorationParams | None = None, novelty: NoveltyMap | None = None):
        self.params = params if params is not None else ExplorationParams()
        p = self.params
        if not p.c_col < 0:
            raise ValueError(f"c_col must be negative (a penalty), got {p.c_col}")
        self.map = novelty if novelty is not None else NoveltyMap(p.delta_ob, p.c_range)
        self._cmax = c_max(p.c_range, p.delta_ob, p.n, p.m)

    def reset(self) -> None:
        """Empty the map (a new episode)."""
        self.map.reset()

    def observe(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M_d, M_c) around ``position`` over the current map."""
        p = self.params
        near = self.map.points[self.map.within(position, p.c_range)]  # E_t
        counts, closest = project(near, position, p.c_range, p.n, p.m)
        return maps_from_projection(counts, closest, p.c_range, self._cmax)

    def step(self, points_world: np.ndarray, position: np.ndarray, collision: bool,
             sensor_origin: np.ndarray | None = None, drone: int = 0, t: float = 0.0,
             observe: bool = True) -> StepResult:
        """Insert a scan (Algorithm 1) and score it (Eq. 10); with ``observe`` also the maps (M_d, M_c) around
        ``position`` over the map after the insertion. ``observe=False`` (a mapping fleet nobody steers by its
        maps) skips them, about half of a large scan's cost; the map and the reward are the same either way."""
        p = self.params
        position = np.asarray(position, np.float64).reshape(3)
        pts = np.asarray(points_world, np.float32).reshape(-1, 3)
        accepted = self.map.insert(pts, position, origins=sensor_origin if sensor_origin is not None else position,
                                   drone=drone, t=t)
        new = pts[accepted]
        reward = float(information_gain(new, position, p.a, p.xi, p.delta_td).sum()) + p.c_col * float(bool(collision))
        density, closeness = self.observe(position) if observe else (None, None)
        return StepResult(reward=reward, new_points=int(accepted.sum()), accepted=accepted,
                          density=density, closeness=closeness)

    def map_points(self) -> np.ndarray:
        """(M, 3) float32: every accepted point (a copy)."""
        return self.map.points.copy()
