"""Experience replay in bounded memory: a preallocated ring of transitions over a ring of
observations, each observation stored once (as the s' of one transition and the s of the next),
maps quantised to uint8.

Transitions from several streams (sims, vectorised envs) interleave freely: each stream remembers
the sequence number of its latest observation, and a transition stores the sequence numbers of its
s and s'. The observation ring holds ``obs_capacity`` ≥ ``capacity`` observations (the slack covers
the first observation of every episode); a transition whose s has been overwritten is never sampled.

Memory is allocated once with ``np.zeros`` (pages are committed by the OS as they are first written),
so a 10^6 buffer costs what it holds, up to ``bytes_per_transition() · capacity``.
"""

from __future__ import annotations

from typing import Hashable

import numpy as np

MAP_KEYS = ("density", "closeness")


def quantise(x: np.ndarray) -> np.ndarray:
    """[0, 1] float → uint8 (round to nearest of 256 levels; error ≤ 1/510)."""
    return np.rint(np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


def dequantise(q: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) / 255.0


class ReplayBuffer:
    def __init__(self, capacity: int, map_shape: tuple[int, int], state_dim: int, obs_capacity: int | None = None):
        if capacity < 1:
            raise ValueError("capacity must be ≥ 1")
        self.capacity = int(capacity)
        self.obs_capacity = int(obs_capacity) if obs_capacity else self.capacity + max(16, self.capacity // 16)
        if self.obs_capacity < 2:
            raise ValueError("obs_capacity must be ≥ 2")
        self.map_shape, self.state_dim = tuple(map_shape), int(state_dim)
        self.maps = np.zeros((self.obs_capacity, 2, *self.map_shape), dtype=np.uint8)
        self.states = np.zeros((self.obs_capacity, self.state_dim), dtype=np.float32)
        self.s_seq = np.zeros(self.capacity, dtype=np.int64)
        self.next_seq = np.zeros(self.capacity, dtype=np.int64)
        self.actions = np.zeros(self.capacity, dtype=np.uint8)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.dones = np.zeros(self.capacity, dtype=np.bool_)
        self.obs_written = 0  # observations ever stored (sequence number of the next one)
        self.written = 0  # transitions ever stored
        self.last: dict[Hashable, int] = {}  # stream → sequence number of its latest observation

    # -- writing
    def _store_obs(self, obs: dict) -> int:
        seq = self.obs_written
        i = seq % self.obs_capacity
        self.maps[i, 0] = quantise(obs["density"])
        self.maps[i, 1] = quantise(obs["closeness"])
        self.states[i] = np.asarray(obs["state"], dtype=np.float32)
        self.obs_written += 1
        return seq

    def start(self, stream: Hashable, obs: dict) -> None:
        """The first observation of an episode of ``stream``."""
        self.last[stream] = self._store_obs(obs)

    def add(self, stream: Hashable, action: int, reward: float, next_obs: dict, done: bool) -> None:
        """One transition of ``stream``: from its latest observation, by ``action``, to ``next_obs``.
        ``done`` is termination (no bootstrap); after a truncation call ``start`` with the reset obs."""
        if stream not in self.last:
            raise KeyError(f"stream {stream!r} has no first observation (call start)")
        s = self.last[stream]
        s2 = self._store_obs(next_obs)
        j = self.written % self.capacity
        self.s_seq[j], self.next_seq[j] = s, s2
        self.actions[j], self.rewards[j], self.dones[j] = action, reward, done
        self.written += 1
        self.last[stream] = s2

    def end(self, stream: Hashable) -> None:
        """Forget a stream's latest observation (it stalled or left)."""
        self.last.pop(stream, None)

    # -- reading
    def _valid(self, idx: np.ndarray) -> np.ndarray:
        return self.s_seq[idx] >= self.obs_written - self.obs_capacity

    def __len__(self) -> int:
        n = min(self.written, self.capacity)
        return int(self._valid(np.arange(n)).sum()) if n else 0

    def _obs(self, seq: np.ndarray) -> dict:
        i = seq % self.obs_capacity
        m = self.maps[i]
        return {"density": m[:, 0], "closeness": m[:, 1], "state": self.states[i]}

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict:
        """A uniform batch of stored transitions (maps as uint8; ``dqn.to_tensors`` scales them)."""
        n = min(self.written, self.capacity)
        if n == 0:
            raise ValueError("the replay buffer is empty")
        idx = rng.integers(0, n, size=batch_size)
        for _ in range(100):  # redraw the (rare) transitions whose s was overwritten
            bad = ~self._valid(idx)
            if not bad.any():
                break
            idx[bad] = rng.integers(0, n, size=int(bad.sum()))
        else:
            raise ValueError("no valid transitions in the replay buffer")
        return {"obs": self._obs(self.s_seq[idx]), "next_obs": self._obs(self.next_seq[idx]),
                "action": self.actions[idx].astype(np.int64), "reward": self.rewards[idx].copy(),
                "done": self.dones[idx].astype(np.float32), "index": idx}

    def bytes_per_transition(self) -> float:
        """Preallocated bytes per transition slot at full capacity (observation ring included)."""
        total = sum(a.nbytes for a in (self.maps, self.states, self.s_seq, self.next_seq, self.actions,
                                       self.rewards, self.dones))
        return total / self.capacity

    # -- checkpoints: only the filled part travels
    def state_dict(self) -> dict:
        no, nt = min(self.obs_written, self.obs_capacity), min(self.written, self.capacity)
        return {"capacity": self.capacity, "obs_capacity": self.obs_capacity, "map_shape": list(self.map_shape),
                "state_dim": self.state_dim, "obs_written": self.obs_written, "written": self.written,
                "last": dict(self.last), "maps": self.maps[:no].copy(), "states": self.states[:no].copy(),
                "s_seq": self.s_seq[:nt].copy(), "next_seq": self.next_seq[:nt].copy(),
                "actions": self.actions[:nt].copy(), "rewards": self.rewards[:nt].copy(),
                "dones": self.dones[:nt].copy()}

    @classmethod
    def from_state_dict(cls, sd: dict) -> "ReplayBuffer":
        buf = cls(sd["capacity"], tuple(sd["map_shape"]), sd["state_dim"], sd["obs_capacity"])
        no, nt = len(sd["maps"]), len(sd["s_seq"])
        buf.maps[:no], buf.states[:no] = sd["maps"], sd["states"]
        for name in ("s_seq", "next_seq", "actions", "rewards", "dones"):
            getattr(buf, name)[:nt] = sd[name]
        buf.obs_written, buf.written, buf.last = int(sd["obs_written"]), int(sd["written"]), dict(sd["last"])
        return buf
