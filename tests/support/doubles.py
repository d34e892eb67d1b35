"""A tiny stand-in exploration environment with the real env's spaces (CONTRACTS.md): Dict of
``density``/``closeness`` maps (n × m, [0, 1]) and ``state`` (scaled position + collision flag),
``Discrete(7)`` actions in ``bus_schema.ACTIONS`` order. It exists so that the learner, the replay
buffer and the benchmarks can be tested in milliseconds without pybullet.

A square grid city with random blocks; each step the drone "sees" the free cells within a radius
that grows with altitude; the reward is the number of newly seen cells, a collision costs
``c_col`` and ends the episode. Density map: seen fraction of each azimuth sector × distance band;
closeness map: nearest block per cell over the radius (1 for none).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

_MOVES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0]])


class ToyExploreEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, size: int = 20, n: int = 16, m: int = 8, max_steps: int = 60, c_col: float = -10.0,
                 block_fraction: float = 0.15, city_seed: int | None = None):
        self.size, self.n, self.m, self.max_steps, self.c_col = size, n, m, max_steps, c_col
        self.block_fraction, self.city_seed = block_fraction, city_seed
        self.observation_space = spaces.Dict({
            "density": spaces.Box(0.0, 1.0, (n, m), np.float32),
            "closeness": spaces.Box(0.0, 1.0, (n, m), np.float32),
            "state": spaces.Box(-1.0, 1.0, (4,), np.float32)})
        self.action_space = spaces.Discrete(7)
        g = np.arange(size)
        self._cells = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2).astype(np.float64)

    def _radius(self) -> float:
        return 3.0 + 1.5 * self.pos[2]

    def _observe(self, collided: bool) -> dict:
        rel = self._cells - self.pos[:2]
        d = np.hypot(rel[:, 0], rel[:, 1])
        r = self._radius()
        near = (d <= r) & (d > 0)
        i = np.minimum(((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * self.n).astype(int), self.n - 1)
        j = np.minimum((d / r * self.m).astype(int), self.m - 1)
        cnt = np.zeros((self.n, self.m))
        seen = np.zeros((self.n, self.m))
        np.add.at(cnt, (i[near], j[near]), 1)
        np.add.at(seen, (i[near], j[near]), self.seen.ravel()[near])
        density = np.where(cnt > 0, seen / np.maximum(cnt, 1), 1.0)
        close = np.ones((self.n, self.m))
        blk = near & self.blocks.ravel()
        np.minimum.at(close, (i[blk], j[blk]), d[blk] / r)
        state = np.array([*(self.pos[:2] / (self.size - 1) * 2 - 1), self.pos[2] / 2 * 2 - 1, float(collided)])
        return {"density": density.astype(np.float32), "closeness": np.clip(close, 0, 1).astype(np.float32),
                "state": np.clip(state, -1, 1).astype(np.float32)}

    def _see(self) -> int:
        d = np.hypot(*(self._cells - self.pos[:2]).T)
        vis = (d <= self._radius()).reshape(self.size, self.size) & ~self.blocks
        new = int((vis & ~self.seen).sum())
        self.seen |= vis
        return new

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = np.random.default_rng(self.city_seed) if self.city_seed is not None else self.np_random
        self.blocks = rng.random((self.size, self.size)) < self.block_fraction
        free = np.argwhere(~self.blocks)
        start = free[self.np_random.integers(len(free))]
        self.pos = np.array([start[0], start[1], 0])
        self.seen = np.zeros_like(self.blocks)
        self.t = 0
        self._see()
        return self._observe(False), {"new_points": 0, "collision": False, "position": self.pos.astype(float)}

    def step(self, action):
        a = int(action)
        if not self.action_space.contains(a):
            raise ValueError(f"unknown action {action!r}")
        self.t += 1
        p = self.pos + _MOVES[a]
        collided = bool(p[0] < 0 or p[1] < 0 or p[0] >= self.size or p[1] >= self.size or p[2] < 0 or p[2] > 2
                        or self.blocks[min(max(p[0], 0), self.size - 1), min(max(p[1], 0), self.size - 1)])
        new = 0
        if not collided:
            self.pos = p
            new = self._see()
        reward = float(new) + (self.c_col if collided else 0.0)
        obs = self._observe(collided)
        return obs, reward, collided, self.t >= self.max_steps and not collided, {
            "new_points": new, "collision": collided, "position": self.pos.astype(float)}


class LockstepPeer:
    """A gymnasium env behind the bus, standing in for a lock-step sim + processor pair: it publishes
    one real ``Step`` message per ``cmd`` on ``aerotwin/{fleet}/drone/{drone}/step`` (the first at
    start), a new episode on a reset cmd, and re-publishes its latest step when no cmd comes within
    ``republish_s`` (as the lock-step sim does). ``stop()`` makes it fall silent (a dead sim)."""

    def __init__(self, session, fleet: str, drone: str, env: gym.Env | None = None, seed: int = 0,
                 republish_s: float = 2.0):
        import threading

        from aerotwin.bus_schema import keys

        self.env = env if env is not None else ToyExploreEnv(city_seed=seed)
        self.fleet, self.drone, self.seed, self.republish_s = fleet, drone, seed, republish_s
        self.position = np.zeros(3)
        self.lock, self.episode, self.t, self.seq, self.steps, self.silent = threading.Lock(), 0, 0, 0, 0, False
        self.last_payload: bytes | None = None
        self.stopping = threading.Event()
        self.pub = session.declare_publisher(keys.step(fleet, drone))
        self.sub = session.declare_subscriber(keys.cmd(fleet, drone), self._on_cmd)
        self._new_episode(seed)
        self.thread = threading.Thread(target=self._republish, daemon=True)
        self.thread.start()

    def _publish(self, obs, reward, done, truncated, collision, new_points) -> None:
        from aerotwin.bus_schema import Step

        pos = np.asarray(self.position, dtype=np.float64)
        msg = Step(t=float(self.steps), seq=self.seq, episode=self.episode, step=self.t,
                   density=obs["density"], closeness=obs["closeness"], position=pos, collision=collision,
                   reward=reward, new_points=new_points, done=done, truncated=truncated)
        self.seq += 1
        self.last_payload, self.last_time = msg.encode(), __import__("time").monotonic()
        if not self.silent:
            self.pub.put(self.last_payload)

    def _new_episode(self, seed) -> None:
        obs, info = self.env.reset(seed=seed)
        self.position = info["position"]
        self.episode += 1
        self.t = 0
        self._publish(obs, 0.0, False, False, False, 0)

    def _on_cmd(self, sample) -> None:
        from aerotwin.bus_schema import Cmd, SchemaError

        try:
            cmd = Cmd.decode(sample.payload.to_bytes())
        except SchemaError:
            return
        with self.lock:
            if self.silent:
                return
            if cmd.reset:
                self._new_episode(cmd.seed)
                return
            if cmd.step != self.t + 1:  # a re-sent cmd for a step already taken
                return
            obs, r, term, trunc, info = self.env.step(cmd.action)
            self.position = info["position"]
            self.t += 1
            self.steps += 1
            self._publish(obs, float(r), bool(term or trunc), bool(trunc), bool(info["collision"]),
                          int(info["new_points"]))

    def _republish(self) -> None:
        import time

        while not self.stopping.wait(0.25):
            with self.lock:
                if not self.silent and self.last_payload and time.monotonic() - self.last_time > self.republish_s:
                    self.pub.put(self.last_payload)
                    self.last_time = time.monotonic()

    def stop(self) -> None:
        """Fall silent mid-episode, like a sim that stopped answering."""
        with self.lock:
            self.silent = True

    def close(self) -> None:
        self.stopping.set()
        self.silent = True
        self.thread.join(timeout=2)
        self.sub.undeclare()
        self.pub.undeclare()


ToyLockstepPeer = LockstepPeer
