"""A policy to fly: a checkpoint's greedy DQN, or a random walk when there is no checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


class RandomPolicy:
    """The paper's random walk: a uniform action per step."""

    name = "random"

    def __init__(self, n_actions: int, rng: np.random.Generator):
        self.n_actions, self.rng, self.meta = int(n_actions), rng, {}

    def act(self, obs: dict) -> int:
        return int(self.rng.integers(self.n_actions))

    def reset(self) -> None:
        pass


class DQNPolicy:
    """ε-greedy actions of a trained Q-network (one observation at a time). ``epsilon`` defaults to
    the checkpoint's ``meta["deploy_epsilon"]`` (else 0.05, the Atari evaluation protocol of Mnih
    2015): a little randomness breaks the loops a deterministic greedy policy falls into, as the
    paper's "balanced exploitation and exploration" at deployment does."""

    name = "dqn"

    def __init__(self, net, meta: dict, epsilon: float | None = None, rng: np.random.Generator | None = None):
        self.net, self.meta, self.n_actions = net, meta, net.n_actions
        self.epsilon = float(meta.get("deploy_epsilon", 0.05) if epsilon is None else epsilon)
        self.rng = rng if rng is not None else np.random.default_rng(0)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", epsilon: float | None = None,
             rng: np.random.Generator | None = None) -> "DQNPolicy":
        import torch

        from .checkpoint import load_policy

        torch.set_num_threads(1)  # one small forward pass per step: threads only contend
        net, meta = load_policy(path, device)
        return cls(net, meta, epsilon, rng)

    @property
    def masked(self) -> bool:
        """The policy was trained with the shield's mask (and acts only over allowed actions)."""
        return bool(self.meta.get("mask", False))

    def act(self, obs: dict) -> int:
        """ε-greedy; with a ``mask`` in ``obs`` (and a masked policy) both the greedy and the random
        choice are among the allowed actions."""
        import torch

        from .dqn import _NEG, to_tensors

        mask = np.asarray(obs["mask"], bool) if (self.masked and "mask" in obs) else None
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            allowed = np.flatnonzero(mask) if mask is not None and mask.any() else np.arange(self.n_actions)
            return int(allowed[self.rng.integers(len(allowed))])
        batched = {k: np.asarray(v)[None] for k, v in obs.items() if k != "mask"}
        with torch.no_grad():
            q = self.net(*to_tensors(batched, next(self.net.parameters()).device, self.net.map_shape))[0]
            if mask is not None:
                q = q.masked_fill(~torch.as_tensor(mask), _NEG)
            return int(q.argmax().item())

    def reset(self) -> None:
        pass


def load_or_random(path: str | None, n_actions: int, rng: np.random.Generator):
    """The checkpoint's policy; without a checkpoint file, a random walk, said clearly in the log."""
    if path and Path(path).is_file():
        pol = DQNPolicy.load(path)
        log.info("deploying DQN policy from %s (%s)", path, pol.meta.get("summary", "no summary"))
        return pol
    log.warning("no checkpoint at %r: deploying a RANDOM WALK policy instead", path)
    return RandomPolicy(n_actions, rng)
