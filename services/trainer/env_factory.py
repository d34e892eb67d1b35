"""Environment factories for in-process training and evaluation: ``aerotwin/DroneLidar-v0`` (or any
registered gymnasium id with the same spaces, e.g. the tests' stand-in), and a wrapper that moves to a
new city every few episodes so that one vector env sees many cities."""

from __future__ import annotations

import logging
from typing import Callable, Sequence

import gymnasium as gym

log = logging.getLogger(__name__)

from aerotwin.core.env_id import ENV_ID, register


def make_env(env_id: str, city_seed: int, **kwargs) -> gym.Env:
    """``gymnasium.make(env_id, city_seed=...)``; the sim's env is registered by id (no sim import)."""
    register()
    return gym.make(env_id, city_seed=city_seed, **kwargs)


class CityCycler(gym.Env):
    """Wraps an env factory: every ``episodes_per_city`` resets it builds the env of the next city seed.
    Spaces are the inner env's (every city has the same spaces)."""

    def __init__(self, factory: Callable[[int], gym.Env], seeds: Sequence[int], episodes_per_city: int = 5,
                 offset: int = 0):
        self.factory, self.seeds, self.per = factory, list(seeds), max(1, int(episodes_per_city))
        self.k, self.episodes = offset % len(self.seeds), 0
        self.inner = factory(self.seeds[self.k])
        self.observation_space, self.action_space = self.inner.observation_space, self.inner.action_space
        self.metadata = getattr(self.inner, "metadata", {})

    @property
    def unwrapped(self):  # the current city's env (city_mesh, map_points, sim)
        return self.inner.unwrapped

    @property
    def city_seed(self) -> int:
        return self.seeds[self.k]

    def reset(self, *, seed=None, options=None):
        if self.episodes and self.episodes % self.per == 0 and len(self.seeds) > 1:
            self.inner.close()
            self.k = (self.k + 1) % len(self.seeds)
            self.inner = self.factory(self.seeds[self.k])
        self.episodes += 1
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        return self.inner.step(action)

    def close(self):
        self.inner.close()


class GuideWrapper(gym.Wrapper):
    """Adds ``info["guide_action"]``: what a guide policy (the frontier explorer) would do from this
    observation, for guided exploration (``Learner.guide_fraction``)."""

    def __init__(self, env: gym.Env, guide_factory: Callable[[], object]):
        super().__init__(env)
        self.guide_factory, self.guide = guide_factory, None

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.guide = self.guide_factory()
        self.guide.reset(self.env)
        info["guide_action"] = int(self.guide.act(obs, self.env, info))
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        if not (term or trunc):
            info["guide_action"] = int(self.guide.act(obs, self.env, info))
        return obs, r, term, trunc, info


def env_kwargs(cfg) -> dict:
    """The sim env's options from the trainer's config; another env id gets none."""
    if cfg.env != ENV_ID:
        return {}
    return {"lidar": cfg.lidar, "noise": cfg.noise, "altitude_lock": cfg.altitude_lock, "max_steps": cfg.max_steps,
            "observation": getattr(cfg, "observation", "explorer"),
            "descend_known_free": bool(getattr(cfg, "descend_known_free", False))}


def obs_layout(space, env=None) -> dict:
    """What the learner needs to know of an observation space: the (n, m) of the maps (flat maps
    take it from the env's exploration params), the state length, the top-down view's shape."""
    shape = tuple(space["density"].shape)
    if len(shape) == 1:
        p = getattr(getattr(env, "unwrapped", env), "params", None)
        if p is None:
            raise ValueError(f"flat maps {shape} and no env params to unflatten them")
        shape = (int(p.n), int(p.m))
    td = space.spaces.get("topdown") if hasattr(space, "spaces") else None
    return {"map_shape": shape, "state_dim": int(space["state"].shape[0]),
            "topdown_shape": tuple(td.shape) if td is not None else None}


def vector_env(cfg, seeds: Sequence[int], n: int, episodes_per_city: int = 5,
               guide: str = "") -> gym.vector.VectorEnv:
    """n in-process envs, env i starting at city seeds[i·len/n] (SyncVectorEnv: the 2-core machine gains
    nothing from subprocesses, and one process keeps the learner's code path the same)."""
    kw = env_kwargs(cfg)
    seeds = list(seeds)

    def one(i: int) -> gym.Env:
        env = CityCycler(lambda s: make_env(cfg.env, s, **kw), seeds, episodes_per_city,
                         offset=i * max(1, len(seeds) // n))
        if guide == "frontier":
            import numpy as np

            from .baselines import FrontierExplorer

            rng = np.random.default_rng(cfg.seed + 7919 * (i + 1))
            env = GuideWrapper(env, lambda: FrontierExplorer(rng))
        return env

    def thunk(i: int):
        return lambda: one(i)

    return gym.vector.SyncVectorEnv([thunk(i) for i in range(n)])
