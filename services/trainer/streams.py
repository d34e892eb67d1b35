"""Lock-step drones over the bus as learner streams: a ``Step`` message → an observation and a
:class:`~aerotwin.trainer.learner.StepInput`, duplicate detection (a lock-step sim re-publishes its
latest scan when its cmd is late), and stall detection (a sim that stops answering mid-episode).

No bus here: ``node.py`` feeds decoded messages in and publishes what comes out.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from aerotwin.bus_schema import SchemaError, Step
from aerotwin.core.scenario import SCENARIO

from .learner import StepInput

log = logging.getLogger(__name__)

SIM_DEFAULT_BOUNDS = SCENARIO.bounds
"""The default procedural city's flyable box (the core's scenario: 120 m square, 50 m ceiling)."""


ALTITUDE_LOCK_ACTIONS = (0, 1, 2, 3, 6)
"""Discrete(5) index k (altitude lock) → bus action id (``bus_schema.ACTIONS``: ±x, ±y, hover)."""


def bus_action(k: int, n_actions: int) -> int:
    """A policy's action index → the Cmd.action id on the bus (identity for the seven actions)."""
    return ALTITUDE_LOCK_ACTIONS[k] if n_actions == 5 else int(k)


def step_to_obs(step: Step, bounds) -> dict:
    """The env's observation from a Step: the two maps and the state (position scaled to [-1, 1] by
    the area bounds, then the collision flag) — the same convention as ``aerotwin/DroneLidar-v0``."""
    b = np.asarray(bounds, dtype=np.float64).reshape(6)
    lo, hi = b[:3], b[3:]
    pos = 2.0 * (np.asarray(step.position, dtype=np.float64) - lo) / np.maximum(hi - lo, 1e-9) - 1.0
    state = np.concatenate([np.clip(pos, -1.0, 1.0), [1.0 if step.collision else 0.0]]).astype(np.float32)
    return {"density": np.asarray(step.density, dtype=np.float32),
            "closeness": np.asarray(step.closeness, dtype=np.float32), "state": state}


@dataclass
class _Drone:
    episode: int = -1
    step: int = -1
    last_seen: float = 0.0
    last_cmd: object = None  # the Cmd last sent, re-sent when the sim re-publishes
    stalled: bool = False


@dataclass
class StreamTracker:
    """Bookkeeping per (fleet, drone). ``drones``: the accepted drone names (empty: any)."""

    fleets: tuple
    drones: tuple = ()
    stall_timeout_s: float = 10.0
    map_shape: tuple | None = None
    state: dict = field(default_factory=dict)
    duplicates: int = 0
    stalls: int = 0

    def check(self, fleet: str, drone: str, step: Step) -> None:
        """Raise SchemaError for a step that decodes but is not ours or does not fit the network."""
        if "*" not in self.fleets and fleet not in self.fleets:
            raise SchemaError(f"step of unknown fleet {fleet!r} (serving {list(self.fleets)})")
        if self.drones and drone not in self.drones:
            raise SchemaError(f"step of unknown drone {drone!r} in fleet {fleet!r} (serving {list(self.drones)})")
        if step.density.shape != step.closeness.shape:
            raise SchemaError(f"density {step.density.shape} and closeness {step.closeness.shape} maps differ")
        if self.map_shape is not None and tuple(step.density.shape) != tuple(self.map_shape):
            raise SchemaError(f"map shape {tuple(step.density.shape)} is not the network's {tuple(self.map_shape)}")

    def accept(self, fleet: str, drone: str, step: Step, now: float, bounds) -> StepInput | None:
        """A StepInput, or None for a re-published step we already have (its cmd must be re-sent)."""
        self.check(fleet, drone, step)
        key = (fleet, drone)
        d = self.state.setdefault(key, _Drone())
        if d.stalled:
            log.info("drone %s/%s answers again after a stall", fleet, drone)
            d.stalled = False
        d.last_seen = now
        if (step.episode, step.step) == (d.episode, d.step):
            self.duplicates += 1
            return None
        first = step.episode != d.episode or step.step == 0
        d.episode, d.step = step.episode, step.step
        return StepInput(stream=key, obs=step_to_obs(step, bounds), reward=float(step.reward),
                         terminated=bool(step.done and not step.truncated), truncated=bool(step.truncated),
                         first=first, new_points=int(step.new_points))

    def sent(self, key, cmd, now: float) -> None:
        d = self.state.setdefault(key, _Drone())
        d.last_cmd, d.last_seen = cmd, now

    def last_cmd(self, key):
        d = self.state.get(key)
        return None if d is None else d.last_cmd

    def stalled(self, now: float) -> list:
        """Streams newly silent for longer than the timeout (each reported once per stall)."""
        out = []
        for key, d in self.state.items():
            if not d.stalled and now - d.last_seen > self.stall_timeout_s:
                d.stalled = True
                self.stalls += 1
                out.append(key)
        return out

    def live(self) -> int:
        return sum(1 for d in self.state.values() if not d.stalled)
