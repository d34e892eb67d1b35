"""Deep Q-learning (Mnih 2013/2015; paper Section 4.4): the Q-network over the two maps and the
drone state, the TD target, and one gradient step.

Observations are dicts of arrays: ``density`` and ``closeness`` (B, n, m) in [0, 1] (azimuth ×
Gall–Peters height bins, world-aligned) and ``state`` (B, k) (scaled position + collision flag).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .params import DQNParams


class QNetwork(nn.Module):
    """A small CNN over the stacked maps (azimuth wraps around: circular padding on that axis), an MLP
    over the state, and an MLP head giving one Q-value per action."""

    def __init__(self, map_shape: tuple[int, int], state_dim: int, n_actions: int,
                 channels: tuple = (16, 32, 32), hidden: int = 128):
        super().__init__()
        self.map_shape, self.state_dim, self.n_actions = tuple(map_shape), int(state_dim), int(n_actions)
        self.channels, self.hidden = tuple(int(c) for c in channels), int(hidden)
        convs, c_in = [], 2
        for i, c in enumerate(self.channels):
            convs.append(nn.Conv2d(c_in, c, kernel_size=3, stride=2))
            c_in = c
        self.convs = nn.ModuleList(convs)
        with torch.no_grad():
            flat = self._features(torch.zeros(1, 2, *self.map_shape)).shape[1]
        self.state_mlp = nn.Sequential(nn.Linear(self.state_dim, 32), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(flat + 32, self.hidden), nn.ReLU(), nn.Linear(self.hidden, self.n_actions))

    def _features(self, maps: torch.Tensor) -> torch.Tensor:
        x = maps
        for conv in self.convs:
            x = F.pad(x, (0, 0, 1, 1), mode="circular")  # azimuth (dim 2) wraps around
            x = F.pad(x, (1, 1, 0, 0))  # height (dim 3) does not
            x = F.relu(conv(x))
        return x.flatten(1)

    def forward(self, maps: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self._features(maps), self.state_mlp(state)], dim=1))

    def spec(self) -> dict:
        return {"map_shape": list(self.map_shape), "state_dim": self.state_dim, "n_actions": self.n_actions,
                "channels": list(self.channels), "hidden": self.hidden}

    @classmethod
    def from_spec(cls, spec: dict) -> "QNetwork":
        return cls(tuple(spec["map_shape"]), spec["state_dim"], spec["n_actions"], tuple(spec["channels"]),
                   spec["hidden"])


def td_target(rewards: torch.Tensor, dones: torch.Tensor, gamma: float, next_q_target: torch.Tensor,
              next_q_online: torch.Tensor | None = None) -> torch.Tensor:
    """y = r + γ · (1 − done) · Q_target(s', a*), a* = argmax_a Q_target(s', a) (DQN), or
    argmax_a Q_online(s', a) when ``next_q_online`` is given (double DQN). ``done`` is termination
    only: a truncated episode still bootstraps."""
    if next_q_online is None:
        best = next_q_target.max(dim=1).values
    else:
        best = next_q_target.gather(1, next_q_online.argmax(dim=1, keepdim=True)).squeeze(1)
    return rewards + gamma * (1.0 - dones) * best


def to_tensors(obs: dict, device: str | torch.device = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Observation dict (batched, float or uint8 maps) → (maps (B,2,n,m) float32, state (B,k) float32)."""
    d, c = np.asarray(obs["density"]), np.asarray(obs["closeness"])
    maps = np.stack([d, c], axis=1)
    t = torch.as_tensor(maps, device=device)
    t = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()
    return t, torch.as_tensor(np.asarray(obs["state"]), dtype=torch.float32, device=device)


@dataclass
class UpdateStats:
    loss: float
    q_mean: float


class DQN:
    """Online and target Q-networks, the optimiser, ε-greedy acting and one gradient step."""

    def __init__(self, map_shape: tuple[int, int], state_dim: int, n_actions: int, params: DQNParams,
                 device: str = "cpu"):
        self.params, self.device, self.n_actions = params, torch.device(device), int(n_actions)
        self.q = QNetwork(map_shape, state_dim, n_actions, params.channels, params.hidden).to(self.device)
        self.q_target = QNetwork(map_shape, state_dim, n_actions, params.channels, params.hidden).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=params.learning_rate)
        self.updates = 0

    @torch.no_grad()
    def greedy(self, obs: dict) -> np.ndarray:
        maps, state = to_tensors(obs, self.device)
        return self.q(maps, state).argmax(dim=1).cpu().numpy()

    def act(self, obs: dict, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """ε-greedy over a batch: a uniform random action with probability ε, else the greedy one."""
        greedy = self.greedy(obs)
        explore = rng.random(len(greedy)) < epsilon
        random = rng.integers(0, self.n_actions, size=len(greedy))
        return np.where(explore, random, greedy).astype(np.int64)

    def update(self, batch: dict) -> UpdateStats:
        """One gradient step on a replay batch (keys obs, next_obs, action, reward, done)."""
        p = self.params
        maps, state = to_tensors(batch["obs"], self.device)
        next_maps, next_state = to_tensors(batch["next_obs"], self.device)
        actions = torch.as_tensor(batch["action"], dtype=torch.int64, device=self.device)
        rewards = torch.as_tensor(batch["reward"], dtype=torch.float32, device=self.device) * p.reward_scale
        dones = torch.as_tensor(batch["done"], dtype=torch.float32, device=self.device)
        with torch.no_grad():
            next_q_target = self.q_target(next_maps, next_state)
            next_q_online = self.q(next_maps, next_state) if p.double_dqn else None
            target = td_target(rewards, dones, p.gamma, next_q_target, next_q_online)
        q_all = self.q(maps, state)
        q = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = F.huber_loss(q, target, delta=p.huber_delta)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), p.max_grad_norm)
        self.optimizer.step()
        self.updates += 1
        return UpdateStats(float(loss.item()), float(q.detach().mean().item()))

    def sync_target(self) -> None:
        """Polyak update with τ (τ = 1, Table 2: a hard copy)."""
        tau = self.params.tau
        with torch.no_grad():
            if tau >= 1.0:
                self.q_target.load_state_dict(self.q.state_dict())
            else:
                for t, s in zip(self.q_target.parameters(), self.q.parameters()):
                    t.mul_(1.0 - tau).add_(s, alpha=tau)
