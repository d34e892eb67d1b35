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
from aerotwin.core.coverage import CoverageMap, CoverageParams, state_tail
from aerotwin.core.exploration_params import ExplorationParams
from aerotwin.core.safety import ActionShield, SafetyParams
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


def step_to_obs(step: Step, bounds, view: "ExplorerView | None" = None) -> dict:
    """The env's observation from a Step, the same convention as ``aerotwin/DroneLidar-v0``: the two
    maps as (n·m,) vectors, the state (position scaled to [-1, 1] by the area bounds, then the
    collision flag), and with ``view`` (the explorer observation) the top-down coverage view, the
    longer state and the shield's ``mask``."""
    b = np.asarray(bounds, dtype=np.float64).reshape(6)
    lo, hi = b[:3], b[3:]
    x = np.asarray(step.position, dtype=np.float64)
    pos = 2.0 * (x - lo) / np.maximum(hi - lo, 1e-9) - 1.0
    head = np.concatenate([np.clip(pos, -1.0, 1.0), [1.0 if step.collision else 0.0]]).astype(np.float32)
    d, c = np.asarray(step.density, dtype=np.float32), np.asarray(step.closeness, dtype=np.float32)
    obs = {"density": d.reshape(-1), "closeness": c.reshape(-1), "state": head}
    if view is not None:
        obs.update(view.observe(x, c, step.step, head, step.ranges))
    return obs


class ExplorerView:
    """The explorer part of one stream's observation on the bus, built with the env's own core objects:
    a :class:`~aerotwin.core.coverage.CoverageMap` fed with the processor's accepted points
    (``map/points``), the last action sent, and the :class:`~aerotwin.core.safety.ActionShield`.
    ``per_episode``: the coverage restarts with each episode of the stream (training, where the
    processor's map does too); off, it keeps the fleet's map (a deployed fleet shares one map)."""

    def __init__(self, bounds, n_actions: int, max_steps: int = SCENARIO.max_steps,
                 params: ExplorationParams | None = None, safety: SafetyParams | None = None,
                 per_episode: bool = True):
        p = params if params is not None else ExplorationParams()
        self.bounds = np.asarray(bounds, np.float64).reshape(6)
        self.n_actions, self.max_steps, self.c_range = int(n_actions), int(max_steps), float(p.c_range)
        self.actions = ALTITUDE_LOCK_ACTIONS if self.n_actions == 5 else tuple(range(7))
        self.coverage = CoverageMap(self.bounds, CoverageParams())
        self.shield = ActionShield(safety if safety is not None else SafetyParams(c_range=p.c_range), p.n, p.m)
        self.per_episode = per_episode
        self.last_action: int | None = None
        self.episode: int | None = None

    def new_episode(self, episode: int) -> None:
        if self.per_episode:
            self.coverage.reset()
        self.last_action, self.episode = None, episode

    def add_points(self, points: np.ndarray, episode: int | None = None, origins: np.ndarray | None = None) -> None:
        """Accepted map points (``MapPoints.points``, with ``sensor_origins``); a point batch of a newer
        episode opens it."""
        if episode is not None and self.per_episode and (self.episode is None or episode > self.episode):
            self.new_episode(episode)  # (the stream's first batch opens its episode too: its step 0 keeps it)
        self.coverage.add(points, origins)

    def sent(self, bus_id: int | None) -> None:
        """The action sent (a bus id; None: a reset) — the next observation's heading."""
        self.last_action = None if bus_id is None else self.actions.index(int(bus_id))

    def observe(self, position: np.ndarray, closeness: np.ndarray, step: int, head: np.ndarray,
                ranges: np.ndarray | None = None) -> dict:
        c = np.asarray(closeness)
        if c.shape != (self.shield.n, self.shield.m):  # the processor's n × m, whatever they are
            self.shield = ActionShield(self.shield.params, *c.shape)
        self.coverage.visit(position)
        state = np.concatenate([head, state_tail(position, self.bounds, self.last_action, self.n_actions, step,
                                                 self.max_steps, self.c_range)]).astype(np.float32)
        return {"topdown": self.coverage.egocentric(position), "state": state,
                "mask": self.shield.mask(closeness, position, self.bounds, self.actions, self.coverage, ranges)}


@dataclass
class _Drone:
    episode: int = -1
    step: int = -1
    last_seen: float = 0.0
    last_cmd: object = None  # the Cmd last sent, re-sent when the sim re-publishes
    stalled: bool = False
    view: ExplorerView | None = None  # the explorer observation's state (None: the paper's state)
    points_in: int = 0  # map/points batches received for this drone
    points_used: int = 0  # of them, the ones accepted steps have accounted for (one per step with new points)


@dataclass
class StreamTracker:
    """Bookkeeping per (fleet, drone). ``drones``: the accepted drone names (empty: any).
    ``observation``: "paper" (the Step alone) or "explorer" (plus each drone's :class:`ExplorerView`,
    fed by :meth:`add_points`; then ``bounds`` and ``n_actions`` must be given). ``shared_map``: every
    drone's view gets all its fleet's points and keeps them across episodes (a deployed fleet's one map);
    off, a drone's view gets its own points and restarts with its episodes (training)."""

    fleets: tuple
    drones: tuple = ()
    stall_timeout_s: float = 10.0
    map_shape: tuple | None = None
    observation: str = "paper"
    bounds: tuple | None = None
    n_actions: int = 7
    max_steps: int = SCENARIO.max_steps
    shared_map: bool = False
    safety: SafetyParams | None = None
    state: dict = field(default_factory=dict)
    duplicates: int = 0
    points_held: int = 0  # steps that came before their own map/points batch and waited for it
    points_late: int = 0  # of them, the ones observed without it (it came too late)
    stalls: int = 0

    def check(self, fleet: str, drone: str, step: Step) -> None:
        """Raise SchemaError for a step that decodes but is not ours or does not fit the network."""
        if "*" not in self.fleets and fleet not in self.fleets:
            raise SchemaError(f"step of unknown fleet {fleet!r} (serving {list(self.fleets)})")
        if self.drones and drone not in self.drones:
            raise SchemaError(f"step of unknown drone {drone!r} in fleet {fleet!r} (serving {list(self.drones)})")
        if step.density.shape != step.closeness.shape:
            raise SchemaError(f"density {step.density.shape} and closeness {step.closeness.shape} maps differ")
        if self.map_shape is not None and (tuple(step.density.shape) != tuple(self.map_shape)
                                           and (step.density.size,) != tuple(self.map_shape)):
            raise SchemaError(f"map shape {tuple(step.density.shape)} is not the network's {tuple(self.map_shape)}")

    def points_missing(self, fleet: str, drone: str, step: Step) -> bool:
        """The explorer view of a training fleet needs this step's own ``map/points`` batch (the processor
        publishes it just before the step, on another key, so it may be decoded after it): True while a
        step with new points is ahead of its batch."""
        if self.observation != "explorer" or self.shared_map or int(step.new_points) <= 0:
            return False
        d = self.state.get((fleet, drone))
        if d is None:  # no batch yet for this drone
            return True
        if (step.episode, step.step) == (d.episode, d.step):  # a re-published step: no new batch
            return False
        return d.points_in <= d.points_used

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
        if int(step.new_points) > 0:
            d.points_used = min(d.points_used + 1, d.points_in)  # a batch that never came is not owed later
        view = self._view(key)
        if view is not None and first and view.episode != step.episode:
            view.new_episode(step.episode)
        return StepInput(stream=key, obs=step_to_obs(step, bounds, view), reward=float(step.reward),
                         terminated=bool(step.done and not step.truncated), truncated=bool(step.truncated),
                         first=first, new_points=int(step.new_points))

    def _view(self, key) -> ExplorerView | None:
        if self.observation != "explorer":
            return None
        d = self.state.setdefault(key, _Drone())
        if d.view is None:
            if self.bounds is None:
                raise ValueError("the explorer observation needs the area bounds")
            d.view = ExplorerView(self.bounds, self.n_actions, self.max_steps, safety=self.safety,
                                  per_episode=not self.shared_map)
        return d.view

    def add_points(self, fleet: str, drone: str, points: np.ndarray, episode: int | None = None,
                   origins: np.ndarray | None = None) -> None:
        """A ``map/points`` batch into the views it belongs to (see the class docstring)."""
        if self.observation != "explorer":
            return
        if self.shared_map:
            for (f, _), d in list(self.state.items()):
                if f == fleet and d.view is not None:
                    d.view.add_points(points, None, origins)
            return
        if self.drones and drone not in self.drones:
            return
        self._view((fleet, drone)).add_points(points, episode, origins)
        self.state[(fleet, drone)].points_in += 1

    def sent(self, key, cmd, now: float) -> None:
        d = self.state.setdefault(key, _Drone())
        d.last_cmd, d.last_seen = cmd, now
        if d.view is not None and cmd is not None:
            d.view.sent(None if getattr(cmd, "reset", False) else int(cmd.action))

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
