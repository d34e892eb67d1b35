"""Baselines to measure the DQN against (issue 5, item 5):

- :class:`RandomWalk` — the paper's baseline: a uniform action each step.
- :class:`FrontierExplorer` — classical frontier-based exploration (Yamauchi 1997, "A frontier-based
  approach for autonomous exploration") on a 2-D occupancy grid at the flight altitude, built from
  the same scans the DQN's maps come from.
- Stable-Baselines3's DQN on the same gymnasium env (:class:`SB3Policy`; trained by :mod:`.sb3`).

A policy here has ``reset(env)`` at the start of an episode and ``act(obs, env, info) -> int``.
"""

from __future__ import annotations

import logging
from collections import deque
from pathlib import Path

import numpy as np

from aerotwin.core.scenario import SCENARIO

log = logging.getLogger(__name__)

# bus_schema.ACTIONS order: +x, -x, +y, -y, +z, -z, hover
_XY_MOVES = {(1, 0): 0, (-1, 0): 1, (0, 1): 2, (0, -1): 3}
UNKNOWN, FREE, OCCUPIED = 0, 1, 2


class RandomWalk:
    name = "random"

    def __init__(self, n_actions: int, rng: np.random.Generator):
        self.n_actions, self.rng = int(n_actions), rng

    def reset(self, env) -> None:
        pass

    def act(self, obs, env=None, info=None) -> int:
        return int(self.rng.integers(self.n_actions))


class OccupancyGrid:
    """A 2-D grid over the area bounds for one altitude band: a cell is OCCUPIED once a return falls
    in it within ``band`` metres of the flight altitude, FREE once a beam crosses it inside the band,
    UNKNOWN until then (Yamauchi 1997 uses evidence grids; counts are enough for a static city)."""

    def __init__(self, bounds, cell: float, band: float = 2.0, ray_step: float = 0.5):
        b = np.asarray(bounds, float).reshape(6)
        self.lo, self.hi, self.cell, self.band, self.ray_step = b[:2], b[3:5], float(cell), float(band), ray_step
        self.shape = tuple(np.maximum(1, np.ceil((self.hi - self.lo) / self.cell).astype(int)))
        self.grid = np.zeros(self.shape, np.uint8)

    def index(self, xy: np.ndarray) -> np.ndarray:
        return np.clip(((np.asarray(xy)[..., :2] - self.lo) / self.cell).astype(int), 0, np.array(self.shape) - 1)

    def inside(self, ij) -> bool:
        return 0 <= ij[0] < self.shape[0] and 0 <= ij[1] < self.shape[1]

    def integrate(self, origin: np.ndarray, points: np.ndarray, z: float) -> None:
        if len(points) == 0:
            return
        o = np.asarray(origin, float)
        d = points - o
        length = np.linalg.norm(d, axis=1)
        k = int(np.ceil(length.max() / self.ray_step)) + 1
        s = np.linspace(0.0, 1.0, k, endpoint=False)[1:]  # along each beam, short of its return
        samples = o + d[:, None, :] * s[None, :, None]
        samples = samples.reshape(-1, 3)
        in_band = np.abs(samples[:, 2] - z) <= self.band
        free = self.index(samples[in_band])
        g = self.grid
        keep = g[free[:, 0], free[:, 1]] != OCCUPIED
        g[free[keep, 0], free[keep, 1]] = FREE
        hits = points[np.abs(points[:, 2] - z) <= self.band]
        occ = self.index(hits)
        g[occ[:, 0], occ[:, 1]] = OCCUPIED

    def clear_sweep(self, origin: np.ndarray, hits_xy: np.ndarray, max_range: float, bins: int = 72) -> None:
        """A 360° sweep whose beams found nothing closer than ``max_range`` in a direction clears the
        cells out to there (max-range readings clear space, as laser-scan occupancy mapping does);
        a direction with a hit clears only up to that hit."""
        o = np.asarray(origin, float)[:2]
        reach = np.full(bins, float(max_range))
        if len(hits_xy):
            d = hits_xy - o
            b = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * bins).astype(int) % bins
            np.minimum.at(reach, b, np.hypot(d[:, 0], d[:, 1]))
        r = int(np.ceil(max_range / self.cell))
        c = self.index(o)
        ii, jj = np.meshgrid(np.arange(c[0] - r, c[0] + r + 1), np.arange(c[1] - r, c[1] + r + 1), indexing="ij")
        ok = (ii >= 0) & (jj >= 0) & (ii < self.shape[0]) & (jj < self.shape[1])
        ii, jj = ii[ok], jj[ok]
        centre = self.lo + (np.stack([ii, jj], 1) + 0.5) * self.cell
        d = centre - o
        dist = np.hypot(d[:, 0], d[:, 1])
        b = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * bins).astype(int) % bins
        free = dist < reach[b] - 0.5 * self.cell
        g = self.grid
        sel = free & (g[ii, jj] != OCCUPIED)
        g[ii[sel], jj[sel]] = FREE

    def frontier_mask(self) -> np.ndarray:
        """FREE cells with an UNKNOWN 4-neighbour (cells on the grid edge see beyond it as walls)."""
        g = self.grid
        unknown = g == UNKNOWN
        nb = np.zeros_like(unknown)
        nb[1:, :] |= unknown[:-1, :]
        nb[:-1, :] |= unknown[1:, :]
        nb[:, 1:] |= unknown[:, :-1]
        nb[:, :-1] |= unknown[:, 1:]
        return (g == FREE) & nb


class FrontierExplorer:
    """Fly to the nearest frontier (breadth-first over known-free cells, one cell = one C_step move),
    holding a survey altitude; hover when no frontier is reachable. Never steps into a cell known to
    be occupied."""

    name = "frontier"

    def __init__(self, rng: np.random.Generator, altitude: float = 6.0, c_step: float = SCENARIO.c_step, band: float = 2.0,
                 use_mask: bool = False):
        self.rng, self.altitude, self.c_step, self.band = rng, float(altitude), float(c_step), float(band)
        self.use_mask = bool(use_mask)  # behind the shield: plan only first moves info["action_mask"] allows

    def reset(self, env) -> None:
        u = env.unwrapped
        self.bounds = np.asarray(u.sim.city.bounds, float)
        self.grid = OccupancyGrid(self.bounds, self.c_step, self.band)
        self._seen = 0
        self.altitude_lock = bool(getattr(u, "altitude_lock", False))
        lidar = getattr(u.sim, "lidar", None)
        self.range = float(getattr(lidar, "range_m", 10.0))
        fov = np.radians(max(abs(getattr(lidar, "fov_down_deg", -15.0)), abs(getattr(lidar, "fov_up_deg", 15.0))))
        self.sweep = self.range * np.cos(min(fov, np.radians(80)))  # horizontal reach of the sweep

    def _position(self, obs) -> np.ndarray:
        b = self.bounds
        return b[:3] + (np.asarray(obs["state"][:3], float) + 1.0) / 2.0 * (b[3:] - b[:3])

    def act(self, obs, env, info=None) -> int:
        x = self._position(obs)
        pts = env.unwrapped.map_points()
        new = np.asarray(pts[self._seen:], float)
        self._seen = len(pts)
        self.grid.integrate(x, new, x[2])
        band = new[np.abs(new[:, 2] - x[2]) <= self.band] if len(new) else new
        self.grid.clear_sweep(x, band[:, :2] if len(band) else np.zeros((0, 2)), self.sweep)
        mask = None
        if self.use_mask and info is not None and "action_mask" in info and not self.altitude_lock:
            mask = np.asarray(info["action_mask"], bool)
        if not self.altitude_lock and abs(x[2] - self.altitude) > self.c_step / 2:
            z = 4 if x[2] < self.altitude else 5  # +z / -z to the survey altitude first
            if mask is None or mask[z]:
                return z
        step = self._first_step_to_frontier(self.grid.index(x), mask)
        if step is None:
            return 6 if not self.altitude_lock else 4  # hover
        a = _XY_MOVES[step]
        return a

    def _first_step_to_frontier(self, start, mask: np.ndarray | None = None) -> tuple[int, int] | None:
        g, frontier = self.grid.grid, self.grid.frontier_mask()
        start = (int(start[0]), int(start[1]))
        first: dict = {start: None}
        queue = deque([start])
        order = list(_XY_MOVES)
        self.rng.shuffle(order)  # break ties between equally near frontiers at random
        while queue:
            c = queue.popleft()
            if c != start and frontier[c]:
                return first[c]
            for dx, dy in order:
                nxt = (c[0] + dx, c[1] + dy)
                if nxt in first or not self.grid.inside(nxt) or g[nxt] == OCCUPIED:
                    continue
                if g[nxt] == UNKNOWN and c != start:
                    continue  # plan through known-free space only
                if c == start and mask is not None and not mask[_XY_MOVES[(dx, dy)]]:
                    continue  # the shield forbids this first move
                first[nxt] = (dx, dy) if c == start else first[c]
                queue.append(nxt)
        return None


class DQNEvalPolicy:
    name = "dqn"

    def __init__(self, path: str | Path, epsilon: float | None = None, rng: np.random.Generator | None = None):
        from .policy import DQNPolicy

        self.inner = DQNPolicy.load(path, epsilon=epsilon, rng=rng)
        self.path, self.n_actions = str(path), self.inner.n_actions
        meta = self.inner.meta
        # the env this checkpoint was trained on: its observation and action set
        self.env_kwargs = {"observation": meta.get("observation", "paper"),
                           "altitude_lock": bool(meta.get("altitude_lock", self.n_actions == 5))}
        if meta.get("descend_known_free"):
            self.env_kwargs["descend_known_free"] = True

    def reset(self, env) -> None:
        pass

    def act(self, obs, env=None, info=None) -> int:
        if info is not None and "action_mask" in info:
            obs = dict(obs, mask=info["action_mask"])
        return self.inner.act(obs)


# ---------------------------------------------------------------- Stable-Baselines3

# The peers are the benchmarks' and the evaluation's, not a drone's: they live in the checkout's bench/checkpoints
# (8 MB the wheel does not carry); from an installed wheel, name the file (sb3:PATH, sb3-ppo:PATH).
SB3_PEERS = Path(__file__).resolve().parents[2] / "bench" / "checkpoints"
SB3_CHECKPOINT = str(SB3_PEERS / "sb3_dqn.zip")
SB3_PPO_CHECKPOINT = str(SB3_PEERS / "sb3_ppo.zip")


class SB3Policy:
    """SB3's DQN (or PPO, ``algo="ppo"``), greedy, on the default (explorer) env with the shield on. The maps
    are (n·m,) vectors and the top-down view a (C, 48, 48) uint8 image: SB3's MultiInputPolicy takes them as
    they are."""

    name = "sb3"
    flatten_maps = True
    # the env it was trained on: shielded by the closeness map and the bounds, without the roof rule (the
    # shield hovers in place of a masked action; with the roof rule it hovers so often that it falls from
    # 413 to 125 mean reward on the 20 eval cities)
    env_kwargs = {"shield": True, "roof_radius": 0.0}

    def __init__(self, path: str | Path = SB3_CHECKPOINT, algo: str = "dqn"):
        from stable_baselines3 import DQN, PPO

        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no SB3 checkpoint there (the peers are in a checkout's bench/checkpoints, "
                                    "not in the wheel: give sb3:PATH or sb3-ppo:PATH)")
        self.model = (PPO if algo == "ppo" else DQN).load(str(path), device="cpu")
        self.n_actions = int(self.model.action_space.n)

    def reset(self, env) -> None:
        pass

    def act(self, obs, env=None, info=None) -> int:
        a, _ = self.model.predict(obs, deterministic=True)
        return int(a)
