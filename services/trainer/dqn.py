"""Deep Q-learning (Mnih 2013/2015; paper Section 4.4): the Q-network over the two maps and the
drone state, the TD target, and one gradient step — with the Rainbow parts that pay off here
(Hessel 2018): n-step returns, a dueling head, double-DQN targets, and an action mask (the
shield of :mod:`aerotwin.core.safety`) applied to both acting and the target's max.

Observations are dicts of arrays: ``density`` and ``closeness`` (B, n, m) or (B, n·m) in [0, 1]
(azimuth × Gall–Peters height bins, world-aligned), ``state`` (B, k), optionally ``topdown``
(B, C, H, W) uint8 (the egocentric coverage view of :mod:`aerotwin.core.coverage`) and ``mask``
(B, A) bool (True = allowed).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .dqn_params import DQNParams

_NEG = -1e9  # the Q-value of a masked action (finite: a fully masked row still has an argmax)


class QNetwork(nn.Module):
    """A small CNN over the stacked maps (azimuth wraps around: circular padding on that axis), an
    optional CNN over the top-down view, an MLP over the state, and a head giving one Q-value per
    action — plain, or dueling: Q = V + A − mean(A) (Wang 2016)."""

    def __init__(self, map_shape: tuple[int, int], state_dim: int, n_actions: int,
                 channels: tuple = (16, 32, 32), hidden: int = 128, topdown_shape: tuple | None = None,
                 dueling: bool = False, topdown_channels: tuple = (16, 32, 32)):
        super().__init__()
        self.map_shape, self.state_dim, self.n_actions = tuple(map_shape), int(state_dim), int(n_actions)
        self.channels, self.hidden = tuple(int(c) for c in channels), int(hidden)
        self.topdown_shape = tuple(int(v) for v in topdown_shape) if topdown_shape else None
        self.dueling, self.topdown_channels = bool(dueling), tuple(int(c) for c in topdown_channels)
        convs, c_in = [], 2
        for i, c in enumerate(self.channels):
            # zero padding on the height axis inside the conv (the azimuth's circular padding is _features')
            convs.append(nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=(0, 1)))
            c_in = c
        self.convs = nn.ModuleList(convs)
        with torch.no_grad():
            flat = self._features(torch.zeros(1, 2, *self.map_shape)).shape[1]
        if self.topdown_shape is not None:
            layers, c_in = [], self.topdown_shape[0]
            for k, c in enumerate(self.topdown_channels):  # 4×4 stride 4, then 3×3 stride 2: 48 → 12 → 6 → 3
                conv = (nn.Conv2d(c_in, c, kernel_size=4, stride=4) if k == 0 else
                        nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1))
                layers += [conv, nn.ReLU()]
                c_in = c
            self.topdown_cnn = nn.Sequential(*layers, nn.Flatten())
            with torch.no_grad():
                flat += self.topdown_cnn(torch.zeros(1, *self.topdown_shape)).shape[1]
        self.state_mlp = nn.Sequential(nn.Linear(self.state_dim, 32 if self.topdown_shape is None else 64), nn.ReLU())
        flat += self.state_mlp[0].out_features
        if self.dueling:
            self.trunk = nn.Sequential(nn.Linear(flat, self.hidden), nn.ReLU())
            self.value = nn.Linear(self.hidden, 1)
            self.advantage = nn.Linear(self.hidden, self.n_actions)
        else:
            self.head = nn.Sequential(nn.Linear(flat, self.hidden), nn.ReLU(), nn.Linear(self.hidden, self.n_actions))

    def _features(self, maps: torch.Tensor) -> torch.Tensor:
        x = maps
        for conv in self.convs:
            x = F.pad(x, (0, 0, 1, 1), mode="circular")  # azimuth (dim 2) wraps around; height: the conv's zeros
            x = F.relu(conv(x))
        return x.flatten(1)

    def forward(self, maps: torch.Tensor, state: torch.Tensor, topdown: torch.Tensor | None = None) -> torch.Tensor:
        parts = [self._features(maps)]
        if self.topdown_shape is not None:
            if topdown is None:
                raise ValueError("this network needs the observation's topdown view")
            parts.append(self.topdown_cnn(topdown))
        parts.append(self.state_mlp(state))
        z = torch.cat(parts, dim=1)
        if not self.dueling:
            return self.head(z)
        h = self.trunk(z)
        a = self.advantage(h)
        return self.value(h) + a - a.mean(dim=1, keepdim=True)

    def spec(self) -> dict:
        return {"map_shape": list(self.map_shape), "state_dim": self.state_dim, "n_actions": self.n_actions,
                "channels": list(self.channels), "hidden": self.hidden,
                "topdown_shape": list(self.topdown_shape) if self.topdown_shape else None, "dueling": self.dueling,
                "topdown_channels": list(self.topdown_channels)}

    @classmethod
    def from_spec(cls, spec: dict) -> "QNetwork":
        return cls(tuple(spec["map_shape"]), spec["state_dim"], spec["n_actions"], tuple(spec["channels"]),
                   spec["hidden"], spec.get("topdown_shape"), bool(spec.get("dueling", False)),
                   tuple(spec.get("topdown_channels", (16, 32, 32))))


def td_target(rewards: torch.Tensor, dones: torch.Tensor, gamma, next_q_target: torch.Tensor,
              next_q_online: torch.Tensor | None = None, next_mask: torch.Tensor | None = None) -> torch.Tensor:
    """y = r + γ · (1 − done) · Q_target(s', a*), a* = argmax_{a allowed} Q_target(s', a) (DQN), or
    argmax_{a allowed} Q_online(s', a) when ``next_q_online`` is given (double DQN). ``done`` is
    termination only: a truncated episode still bootstraps. ``gamma`` may be a per-sample tensor
    (γ^k of a k-step transition, whose ``rewards`` are then Σ γ^i r_i). ``next_mask``: the allowed
    actions at s' (all when None)."""
    if next_mask is not None:
        next_q_target = next_q_target.masked_fill(~next_mask, _NEG)
        if next_q_online is not None:
            next_q_online = next_q_online.masked_fill(~next_mask, _NEG)
    if next_q_online is None:
        best = next_q_target.max(dim=1).values
    else:
        best = next_q_target.gather(1, next_q_online.argmax(dim=1, keepdim=True)).squeeze(1)
    return rewards + gamma * (1.0 - dones) * best


def to_tensors(obs: dict, device: str | torch.device = "cpu", map_shape: tuple | None = None):
    """Observation dict (batched, float or uint8 maps) → (maps (B,2,n,m) float32, state (B,k) float32),
    plus topdown (B,C,H,W) float32 in [0, 1] when the observation has one. Flat (B, n·m) maps are
    reshaped to ``map_shape``."""
    if "maps" in obs:  # the replay's batches: both maps already stacked, (B, 2, n, m) uint8
        maps = np.asarray(obs["maps"])
    else:
        d, c = np.asarray(obs["density"]), np.asarray(obs["closeness"])
        if map_shape is not None and d.ndim == 2:
            d, c = d.reshape(len(d), *map_shape), c.reshape(len(c), *map_shape)
        maps = np.stack([d, c], axis=1)
    t = torch.as_tensor(maps, device=device)
    t = t.float().div_(255.0) if t.dtype == torch.uint8 else t.float()
    state = torch.as_tensor(np.asarray(obs["state"]), dtype=torch.float32, device=device)
    if "topdown" not in obs:
        return t, state
    td = torch.as_tensor(np.asarray(obs["topdown"]), device=device)
    # in place only on the new float copy of a uint8 view (a float input shares the caller's memory)
    td = td.float().div_(255.0) if td.dtype == torch.uint8 else td.float() / 255.0
    return t, state, td


def mask_tensor(obs: dict, n_actions: int, batch: int, device) -> torch.Tensor | None:
    m = obs.get("mask")
    if m is None:
        return None
    return torch.as_tensor(np.asarray(m, bool).reshape(batch, n_actions), device=device)


@dataclass
class UpdateStats:
    loss: float
    q_mean: float


class DQN:
    """Online and target Q-networks, the optimiser, masked ε-greedy acting and one gradient step."""

    def __init__(self, map_shape: tuple[int, int], state_dim: int, n_actions: int, params: DQNParams,
                 device: str = "cpu", topdown_shape: tuple | None = None):
        self.params, self.device, self.n_actions = params, torch.device(device), int(n_actions)
        self.map_shape = tuple(map_shape)

        def net() -> QNetwork:
            return QNetwork(map_shape, state_dim, n_actions, params.channels, params.hidden, topdown_shape,
                            params.dueling).to(self.device)

        self.q, self.q_target = net(), net()
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        # fused: one kernel over all parameters instead of ~10 small ops per tensor (the same Adam; 1.8 → 0.35 ms a
        # step on this network, one CPU thread)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=params.learning_rate,
                                          fused=self.device.type in ("cpu", "cuda") or None)
        self.updates = 0
        # held while the weights change in place (optimiser step, target copy) and while acting reads them: a
        # learner thread (Learner.pipelined) never lets an action see half an update
        self.lock = threading.Lock()

    def _q(self, net: QNetwork, obs: dict) -> torch.Tensor:
        return net(*to_tensors(obs, self.device, self.map_shape))

    @torch.no_grad()
    def greedy(self, obs: dict) -> np.ndarray:
        with self.lock:
            q = self._q(self.q, obs)
        m = mask_tensor(obs, self.n_actions, q.shape[0], self.device)
        if m is not None:
            q = q.masked_fill(~m, _NEG)
        return q.argmax(dim=1).cpu().numpy()

    def act(self, obs: dict, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """ε-greedy over a batch: a uniform random allowed action with probability ε, else the greedy one."""
        greedy = self.greedy(obs)
        explore = rng.random(len(greedy)) < epsilon
        random = random_allowed(obs.get("mask"), len(greedy), self.n_actions, rng)
        return np.where(explore, random, greedy).astype(np.int64)

    def update(self, batch: dict) -> UpdateStats:
        """One gradient step on a replay batch (keys obs, next_obs, action, reward, done; optional
        nstep: k of each k-step transition, whose target discounts by γ^k)."""
        p = self.params
        actions = torch.as_tensor(batch["action"], dtype=torch.int64, device=self.device)
        rewards = torch.as_tensor(batch["reward"], dtype=torch.float32, device=self.device) * p.reward_scale
        dones = torch.as_tensor(batch["done"], dtype=torch.float32, device=self.device)
        gamma = p.gamma
        if "nstep" in batch:
            gamma = torch.pow(torch.tensor(p.gamma, dtype=torch.float32, device=self.device),
                              torch.as_tensor(batch["nstep"], dtype=torch.float32, device=self.device))
        nxt = batch["next_obs"]
        with torch.no_grad():
            tn = to_tensors(nxt, self.device, self.map_shape)  # once for both networks
            next_q_target = self.q_target(*tn)
            next_q_online = self.q(*tn) if p.double_dqn else None
            next_mask = mask_tensor(nxt, self.n_actions, len(actions), self.device)
            target = td_target(rewards, dones, gamma, next_q_target, next_q_online, next_mask)
        q_all = self._q(self.q, batch["obs"])
        q = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = F.huber_loss(q, target, delta=p.huber_delta)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), p.max_grad_norm, foreach=True)
        with self.lock:
            self.optimizer.step()
        self.updates += 1
        return UpdateStats(float(loss.item()), float(q.detach().mean().item()))

    def sync_target(self) -> None:
        """Polyak update with τ (τ = 1, Table 2: a hard copy)."""
        tau = self.params.tau
        with torch.no_grad(), self.lock:
            if tau >= 1.0:
                self.q_target.load_state_dict(self.q.state_dict())
            else:
                for t, s in zip(self.q_target.parameters(), self.q.parameters()):
                    t.mul_(1.0 - tau).add_(s, alpha=tau)


def random_allowed(mask, batch: int, n_actions: int, rng: np.random.Generator) -> np.ndarray:
    """One uniform draw per row among the allowed actions (all actions when ``mask`` is None)."""
    if mask is None:
        return rng.integers(0, n_actions, size=batch)
    m = np.asarray(mask, bool).reshape(batch, n_actions)
    u = rng.random((batch, n_actions))
    u[~m] = -1.0
    return u.argmax(axis=1)
