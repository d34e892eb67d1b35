"""In-process training: the learner on vectorised gymnasium envs (the same Learner.observe path as the bus)."""

from __future__ import annotations

import logging
import signal
import threading

import numpy as np

from .checkpoint import policy_meta
from .config import InProcessTrainingConfig, parse_seed_range
from .env_factory import obs_layout, vector_env
from .learner import run_vector_env
from .run import TrainingRun

log = logging.getLogger(__name__)


def random_walk_rollout(envs, steps: int, seed: int) -> dict:
    """The paper's baseline on the same envs: per-episode and per-step rewards of uniform actions."""
    rng = np.random.default_rng(seed)
    n = envs.num_envs
    envs.reset(seed=seed)
    ep_r, step_r, running, restarting = [], [], np.zeros(n), np.zeros(n, bool)
    while len(step_r) < steps:
        _, rew, term, trunc, _ = envs.step(rng.integers(envs.single_action_space.n, size=n))
        for i in range(n):
            if restarting[i]:
                restarting[i] = False
                continue
            step_r.append(float(rew[i]))
            running[i] += rew[i]
            if term[i] or trunc[i]:
                ep_r.append(float(running[i]))
                running[i] = 0.0
                restarting[i] = True
    return {"episode_rewards": ep_r, "step_rewards": step_r}


def train_inprocess(cfg: InProcessTrainingConfig) -> int:
    seeds = parse_seed_range(cfg.city_seeds)
    envs = vector_env(cfg, seeds, cfg.envs, guide=cfg.guide)
    space = envs.single_observation_space
    layout = obs_layout(space, envs.envs[0])
    shape = layout["map_shape"]
    n_actions = int(envs.single_action_space.n)
    city = getattr(getattr(envs.envs[0].unwrapped, "sim", None), "city", None)
    meta = policy_meta(cfg, source="in-process", map_shape=shape, n_actions=n_actions,
                       observation="explorer" if "topdown" in space.spaces else "paper",
                       area_bounds=getattr(city, "bounds", None), env=cfg.env, lidar=cfg.lidar,
                       city_seeds=cfg.city_seeds, guide=cfg.guide, guide_fraction=cfg.guide_fraction)
    run = TrainingRun(cfg, shape, layout["state_dim"], n_actions, meta, layout["topdown_shape"], cfg.mask)
    run.learner.guide_fraction = cfg.guide_fraction if cfg.guide else 0.0
    log.info("in-process training: %d × %s, city seeds %s, %d steps", cfg.envs, cfg.env, cfg.city_seeds,
             cfg.total_steps)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:  # finish the current step, then write everything
        log.warning("signal %d: stopping at step %d, writing the checkpoint", signum, run.learner.global_step)
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
    run_vector_env(run.learner, envs, cfg.total_steps, cfg.seed + run.learner.global_step, on_tick=run.tick,
                   progress=cfg.progress, should_stop=stop.is_set)
    rw = random_walk_rollout(envs, max(2000, cfg.total_steps // 10), cfg.seed + 12345)
    envs.close()
    run.finish(rw)
    log.info("done: %s; random walk mean episode reward %.1f over %d episodes", run.summary(),
             np.mean(rw["episode_rewards"]) if rw["episode_rewards"] else float("nan"), len(rw["episode_rewards"]))
    return 0
