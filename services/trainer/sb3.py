"""The Stable-Baselines3 peers: SB3's DQN trained with the trainer's config (the same Table-2 values, schedule,
cities and env steps as ours), and SB3's PPO with its own defaults on the same env, cities and env steps; saved
where :class:`~aerotwin.trainer.baselines.SB3Policy` loads them.

    python -m aerotwin.trainer.sb3 --envs 4 --total-steps 150000 --save-policy OUT.zip               # DQN
    python -m aerotwin.trainer.sb3 --algo ppo --envs 4 --total-steps 150000 --save-policy OUT.zip    # PPO
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .baselines import SB3_CHECKPOINT, SB3_PPO_CHECKPOINT
from .config import parse_seed_range
from .env_factory import CityCycler, env_kwargs, make_env

log = logging.getLogger(__name__)


def train_sb3(cfg, total_steps: int, out: str | Path, n_envs: int = 4, algo: str = "dqn") -> Path:
    """SB3 DQN with the same Table-2 settings, schedule and training cities as ours (same env steps); or
    (``algo="ppo"``) SB3's PPO with SB3's own defaults (an on-policy learner has none of Table 2's replay
    settings), the same env, cities, reward scale and env steps."""
    if algo not in ("dqn", "ppo"):
        raise ValueError(f"algo must be 'dqn' or 'ppo', got {algo!r}")
    import torch
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    seeds = parse_seed_range(cfg.city_seeds)
    kw = dict(env_kwargs(cfg), shield=True)  # the shield the DQN's mask gives, applied by the env
    import gymnasium as gym

    def one(i: int):  # the same reward scaling as ours (the Huber loss sees the same numbers)
        env = CityCycler(lambda s: make_env(cfg.env, s, **kw), seeds, 5, offset=i * max(1, len(seeds) // n_envs))
        return gym.wrappers.TransformReward(env, lambda r: r * cfg.reward_scale)

    venv = DummyVecEnv([lambda i=i: one(i) for i in range(n_envs)])
    if algo == "ppo":
        model = PPO("MultiInputPolicy", venv, gamma=cfg.gamma, seed=cfg.seed, device="cpu", verbose=0)
    else:
        model = DQN("MultiInputPolicy", venv, learning_rate=cfg.learning_rate, buffer_size=min(cfg.buffer_size, total_steps),
                    learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
                    train_freq=max(1, cfg.train_freq // n_envs),  # SB3 counts vector steps: same updates per env step
                    gradient_steps=cfg.gradient_steps,
                    target_update_interval=cfg.target_update_interval,  # SB3 divides this by n_envs itself
                    exploration_fraction=cfg.eps_fraction, exploration_initial_eps=cfg.eps_start,
                    exploration_final_eps=cfg.eps_end, max_grad_norm=cfg.max_grad_norm, seed=cfg.seed, device="cpu",
                    verbose=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from stable_baselines3.common.callbacks import CheckpointCallback

    every = CheckpointCallback(save_freq=max(1, 20_000 // n_envs), save_path=str(out.parent / "sb3_partial"),
                               name_prefix=out.stem)  # a stopped run still leaves a model
    model.learn(total_timesteps=total_steps, progress_bar=False, callback=every)
    model.save(str(out))
    venv.close()
    log.info("SB3 %s: %d steps, saved to %s", algo.upper(), total_steps, out)
    return out.with_suffix(".zip") if out.suffix != ".zip" else out


def sb3_main(argv: list[str] | None = None) -> int:
    """``python -m aerotwin.trainer.sb3 --total-steps N --save-policy OUT.zip [trainer flags]``:
    train the SB3 peer with the trainer's config (same Table-2 values, schedule, cities)."""
    from aerotwin.common.runtime import setup_logging

    from .config import InProcessTrainingConfig

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", choices=("dqn", "ppo"), default="dqn", help="the SB3 learner (default dqn)")
    known, rest = pre.parse_known_args(sys.argv[1:] if argv is None else argv)
    cfg = InProcessTrainingConfig.from_args(rest, prog="python -m aerotwin.trainer.sb3 [--algo dqn|ppo]")
    setup_logging(cfg.log_level)
    default = SB3_CHECKPOINT if known.algo == "dqn" else SB3_PPO_CHECKPOINT
    train_sb3(cfg, cfg.total_steps, cfg.save_policy or default, n_envs=max(1, cfg.envs or 4), algo=known.algo)
    return 0


if __name__ == "__main__":
    raise SystemExit(sb3_main())
