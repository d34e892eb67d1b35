"""Experience replay in bounded memory: a preallocated ring of transitions over a ring of
observations, each observation stored once (as the s' of one transition and the s of the next),
maps quantised to uint8 (a ``topdown`` view is uint8 already; an action mask is stored as bools).
A transition may span k steps (n-step returns): it stores the discounted reward sum and k.

Transitions from several streams (sims, vectorised envs) interleave freely: each stream remembers
the sequence number of its latest observation, and a transition stores the sequence numbers of its
s and s'. The observation ring holds ``obs_capacity`` ≥ ``capacity`` observations (the slack covers
the first observation of every episode); a transition whose s has been overwritten is never sampled.

Memory is allocated once, every array in one anonymous mapping whose pages, like those of ``np.zeros``,
are resident only once written: a 10^6 buffer built and left alone costs what it holds, up to
``bytes_per_transition() · capacity``. A long-running trainer commits it at start (``TrainingRun`` does:
:meth:`ReplayBuffer.commit`, in a thread while training starts; 12.5 GiB for the explorer observation's
10^6 transitions): the process's RSS is then its final size within its first minute, so a soak sees no
growth from the buffer filling, and a buffer the machine cannot hold fails at start (``TrainingRun``
first compares it with the memory available; ENOMEM or the OOM killer in the commit), not hours in.
"""

from __future__ import annotations

import errno
import mmap
import os
from typing import Hashable

import numpy as np

MAP_KEYS = ("density", "closeness")


def quantise(x: np.ndarray) -> np.ndarray:
    """[0, 1] float → uint8 (round to nearest of 256 levels; error ≤ 1/510)."""
    return np.rint(np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


def dequantise(q: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) / 255.0


class ReplayBuffer:
    """``map_shape``: the (n, m) of the two Gall–Peters maps (observations may carry them flat, n·m);
    ``topdown_shape``: (C, H, W) of a uint8 ``topdown`` view, if the observations have one;
    ``mask_dim``: the length of an action mask stored with each observation (0: none)."""

    def __init__(self, capacity: int, map_shape: tuple[int, int], state_dim: int, obs_capacity: int | None = None,
                 topdown_shape: tuple | None = None, mask_dim: int = 0):
        if capacity < 1:
            raise ValueError("capacity must be ≥ 1")
        self.capacity = int(capacity)
        self.obs_capacity = int(obs_capacity) if obs_capacity else self.capacity + max(16, self.capacity // 16)
        if self.obs_capacity < 2:
            raise ValueError("obs_capacity must be ≥ 2")
        self.map_shape, self.state_dim = tuple(map_shape), int(state_dim)
        self.topdown_shape = tuple(topdown_shape) if topdown_shape else None
        self.mask_dim = int(mask_dim)
        o, c = self.obs_capacity, self.capacity
        layout = {"maps": ((o, 2, *self.map_shape), np.uint8), "states": ((o, self.state_dim), np.float32),
                  "topdown": ((o, *self.topdown_shape), np.uint8) if self.topdown_shape else None,
                  "masks": ((o, self.mask_dim), np.bool_) if self.mask_dim else None,
                  "s_seq": ((c,), np.int64), "next_seq": ((c,), np.int64), "actions": ((c,), np.uint8),
                  "rewards": ((c,), np.float32), "dones": ((c,), np.bool_), "nsteps": ((c,), np.uint8)}
        # One anonymous mapping for every array: its pages are zero and not resident until first written (as
        # with np.zeros), and commit() can make all of it resident in place, from another thread.
        sizes = {n: int(np.prod(sh)) * np.dtype(dt).itemsize for n, (sh, dt) in
                 ((n, v) for n, v in layout.items() if v is not None)}
        offsets, total = {}, 0
        for n, size in sizes.items():
            offsets[n], total = total, total + -(-size // _PAGE) * _PAGE
        self._block = mmap.mmap(-1, max(total, _PAGE), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        for n, v in layout.items():
            setattr(self, n, None if v is None else
                    np.frombuffer(self._block, v[1], int(np.prod(v[0])), offsets[n]).reshape(v[0]))
        if self.masks is not None:
            self.masks[...] = True  # no mask stored: every action allowed
        self.nsteps[...] = 1  # k of a k-step transition (the target uses γ^k)
        self.obs_written = 0  # observations ever stored (sequence number of the next one)
        self.written = 0  # transitions ever stored
        self.last: dict[Hashable, int] = {}  # stream → sequence number of its latest observation

    def commit(self, chunk_bytes: int = 64 << 20) -> int:
        """Make the whole buffer resident now; returns its bytes. ``madvise(MADV_POPULATE_WRITE)`` (Linux ≥ 5.14)
        on the buffer's one mapping, ``chunk_bytes`` at a time: the kernel allocates each page as if written,
        without changing a value, so this may run in a thread while the learner stores (the call releases the
        GIL). A machine that cannot hold the buffer fails here (ENOMEM → MemoryError, or the OOM killer), not
        hours later. Raises OSError where the kernel has no MADV_POPULATE_WRITE."""
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
        base = ctypes.addressof(ctypes.c_char.from_buffer(self._block))
        size = len(self._block)
        for at in range(0, size, chunk_bytes):
            if libc.madvise(base + at, min(chunk_bytes, size - at), _MADV_POPULATE_WRITE) != 0:
                err = ctypes.get_errno()
                if err == errno.ENOMEM:
                    raise MemoryError(f"the replay buffer's {size / 2**30:.1f} GiB do not fit in memory "
                                      f"({at / 2**30:.1f} GiB committed)")
                raise OSError(err, f"madvise(MADV_POPULATE_WRITE): {os.strerror(err)}")
        return size

    # -- writing
    def store(self, obs: dict) -> int:
        """Store one observation; returns its sequence number."""
        seq = self.obs_written
        i = seq % self.obs_capacity
        self.maps[i, 0] = quantise(np.asarray(obs["density"]).reshape(self.map_shape))
        self.maps[i, 1] = quantise(np.asarray(obs["closeness"]).reshape(self.map_shape))
        self.states[i] = np.asarray(obs["state"], dtype=np.float32)
        if self.topdown is not None:
            self.topdown[i] = obs["topdown"]
        if self.masks is not None:
            m = obs.get("mask")
            self.masks[i] = True if m is None else np.asarray(m, bool)
        self.obs_written += 1
        return seq

    _store_obs = store

    def start(self, stream: Hashable, obs: dict) -> int:
        """The first observation of an episode of ``stream``; returns its sequence number."""
        self.last[stream] = self.store(obs)
        return self.last[stream]

    def add_transition(self, s_seq: int, action: int, reward: float, next_seq: int, done: bool, k: int = 1) -> None:
        """A k-step transition between two stored observations: ``reward`` = Σ_{i<k} γ^i r_i, ``done``:
        the episode terminated within the k steps (no bootstrap)."""
        j = self.written % self.capacity
        self.s_seq[j], self.next_seq[j] = s_seq, next_seq
        self.actions[j], self.rewards[j], self.dones[j], self.nsteps[j] = action, reward, done, k
        self.written += 1

    def add(self, stream: Hashable, action: int, reward: float, next_obs: dict, done: bool) -> int:
        """One transition of ``stream``: from its latest observation, by ``action``, to ``next_obs``.
        ``done`` is termination (no bootstrap); after a truncation call ``start`` with the reset obs.
        Returns the sequence number of ``next_obs``."""
        if stream not in self.last:
            raise KeyError(f"stream {stream!r} has no first observation (call start)")
        s = self.last[stream]
        s2 = self.store(next_obs)
        self.add_transition(s, action, reward, s2, done)
        self.last[stream] = s2
        return s2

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
        out = {"maps": m, "density": m[:, 0], "closeness": m[:, 1], "state": self.states[i]}
        if self.topdown is not None:
            out["topdown"] = self.topdown[i]
        if self.masks is not None:
            out["mask"] = self.masks[i]
        return out

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict:
        """A uniform batch of stored transitions (maps as uint8, also stacked as ``maps`` (B, 2, n, m), the layout
        the network takes; ``dqn.to_tensors`` scales them)."""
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
                "done": self.dones[idx].astype(np.float32), "nstep": self.nsteps[idx].astype(np.float32),
                "index": idx}

    def bytes_per_transition(self) -> float:
        """Preallocated bytes per transition slot at full capacity (observation ring included)."""
        total = sum(a.nbytes for a in (self.maps, self.states, self.s_seq, self.next_seq, self.actions,
                                       self.rewards, self.dones, self.nsteps, self.topdown, self.masks)
                    if a is not None)
        return total / self.capacity

    # -- checkpoints: only the filled part travels
    def state_dict(self) -> dict:
        """The filled part as *views* of the buffer, not copies (valid until the buffer is next written):
        ``checkpoint.save_state`` writes them straight from this memory. Copies here, pickled, took a full 2.5 GB
        buffer's checkpoint to 7.6x the resident RSS and 60 s a save (``bench/checkpoint.py``)."""
        no, nt = min(self.obs_written, self.obs_capacity), min(self.written, self.capacity)
        sd = {"capacity": self.capacity, "obs_capacity": self.obs_capacity, "map_shape": list(self.map_shape),
              "state_dim": self.state_dim, "obs_written": self.obs_written, "written": self.written,
              "topdown_shape": list(self.topdown_shape) if self.topdown_shape else None, "mask_dim": self.mask_dim,
              "last": dict(self.last), "maps": self.maps[:no], "states": self.states[:no]}
        if self.topdown is not None:
            sd["topdown"] = self.topdown[:no]
        if self.masks is not None:
            sd["masks"] = self.masks[:no]
        for name in _TRANSITION_FIELDS:
            sd[name] = getattr(self, name)[:nt]
        return sd

    @classmethod
    def from_state_dict(cls, sd: dict) -> "ReplayBuffer":
        """From :meth:`state_dict`'s arrays, as numpy arrays or as the CPU tensors a checkpoint stores."""
        buf = cls(sd["capacity"], tuple(sd["map_shape"]), sd["state_dim"], sd["obs_capacity"],
                  sd.get("topdown_shape"), sd.get("mask_dim", 0))
        no, nt = len(sd["maps"]), len(sd["s_seq"])
        buf.maps[:no], buf.states[:no] = _array(sd["maps"]), _array(sd["states"])
        if buf.topdown is not None:
            buf.topdown[:no] = _array(sd["topdown"])
        if buf.masks is not None:
            buf.masks[:no] = _array(sd["masks"])
        for name in _TRANSITION_FIELDS:
            if name in sd:
                getattr(buf, name)[:nt] = _array(sd[name])
        buf.obs_written, buf.written, buf.last = int(sd["obs_written"]), int(sd["written"]), dict(sd["last"])
        return buf


def _array(x) -> np.ndarray:
    """A numpy array (older checkpoints) or a CPU tensor (``save_state`` writes tensors), as numpy, no copy."""
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)


_TRANSITION_FIELDS = ("s_seq", "next_seq", "actions", "rewards", "dones", "nsteps")
_OBS_FIELDS = ("maps", "states", "topdown", "masks")
_PAGE = mmap.PAGESIZE
_MADV_POPULATE_WRITE = 23  # <linux/mman.h>; Python's mmap module does not name it
