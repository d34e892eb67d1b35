"""The trainer on the bus: train against lock-step sims (``--fleets``) or serve a checkpoint
(``--deploy``). Wiring only: StreamTracker, Learner and the policies do the work."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from aerotwin.bus_schema import ACTION_RESET, Cmd, MapPoints, Step, TrainerMetrics, keys
from aerotwin.common.runtime import FIFO, Node

from aerotwin.core.safety import SafetyParams
from aerotwin.core.scenario import SCENARIO

from .config import BusTrainingConfig, DeployConfig, Program
from .streams import SIM_DEFAULT_BOUNDS, StreamTracker, bus_action

log = logging.getLogger(__name__)


def run(cfg: Program) -> int:
    """Run the program whose config this is (``TrainerConfig.program()`` chose it)."""
    if isinstance(cfg, DeployConfig):
        return DeployNode(cfg).run()
    if isinstance(cfg, BusTrainingConfig):
        return BusTrainerNode(cfg).run()
    from .train import train_inprocess

    return train_inprocess(cfg)


class _Cmds:
    """One declared cmd publisher per drone; a reset cmd after a done, else the action."""

    def __init__(self, node: Node, seed: int, n_actions: int):
        self.node, self.pubs, self.rng, self.seq, self.n_actions = node, {}, np.random.default_rng(seed), 0, n_actions

    def send(self, fleet: str, drone: str, action: int | None, step: int) -> Cmd:
        if (fleet, drone) not in self.pubs:  # block: a lost cmd stalls a lock-step sim
            self.pubs[(fleet, drone)] = self.node.publisher(keys.cmd(fleet, drone), block=True)
        if action is None:
            cmd = Cmd(t=time.time(), seq=self.seq, action=ACTION_RESET, step=0, reset=True,
                      seed=int(self.rng.integers(2**31 - 1)))
        else:
            cmd = Cmd(t=time.time(), seq=self.seq, action=bus_action(action, self.n_actions), step=step + 1)
        self.seq += 1
        self.pubs[(fleet, drone)].put(cmd)
        return cmd

    def resend(self, fleet: str, drone: str, cmd: Cmd | None) -> None:
        if cmd is not None:
            self.pubs[(fleet, drone)].put(cmd)


class DeployNode:
    """A checkpoint flying drones: each step of a drone gets the policy's action (a reset after a done)."""

    def __init__(self, cfg: DeployConfig):
        from .policy import load_or_random

        self.cfg = cfg
        self.policy = load_or_random(cfg.deploy, 5 if cfg.altitude_lock else 7, np.random.default_rng(cfg.seed))
        meta = self.policy.meta
        self.bounds = cfg.area_bounds or meta.get("area_bounds") or SIM_DEFAULT_BOUNDS
        shape = meta.get("map_shape")
        self.observation = meta.get("observation", "paper")
        self.tracker = StreamTracker((cfg.fleet,), tuple(cfg.drone), cfg.stall_timeout_s,
                                     tuple(shape) if shape else None, observation=self.observation,
                                     bounds=tuple(self.bounds), n_actions=self.policy.n_actions,
                                     max_steps=int(meta.get("max_steps", SCENARIO.max_steps)),
                                     shared_map=cfg.shared_map,
                                     safety=SafetyParams(descend_known_free=bool(meta.get("descend_known_free"))))
        self.lock = threading.Lock()  # the points worker and the step worker share the views

    def run(self) -> int:
        cfg = self.cfg
        with Node("trainer", cfg) as node:
            self.node = node
            self.cmds = _Cmds(node, cfg.seed, self.policy.n_actions)
            node.values.update(mode="deploy", policy=self.policy.name, checkpoint=str(cfg.deploy),
                               observation=self.observation)
            if self.observation == "explorer":  # FIFO: the coverage view must see every accepted point
                node.subscribe(keys.map_points(cfg.fleet), MapPoints, self.on_points, policy=FIFO)
            # FIFO: every step gets its action, in order (a lock-step drone waits for it)
            node.subscribe(keys.step(cfg.fleet, "*"), Step, self.on_step, policy=FIFO)
            node.spin()
        return 0

    def on_step(self, msg: Step, key: str) -> None:
        fleet, drone, _ = keys.parse_drone_key(key)
        with self.lock:
            inp = self.tracker.accept(fleet, drone, msg, time.monotonic(), self.bounds)  # SchemaError: unknown drone
            if inp is None:  # a lock-step sim re-published: our cmd was lost or late
                self.cmds.resend(fleet, drone, self.tracker.last_cmd((fleet, drone)))
                return
            action = None if msg.done else self.policy.act(inp.obs)
            self.tracker.sent((fleet, drone), self.cmds.send(fleet, drone, action, msg.step), time.monotonic())
        self.node.values["actions"] = self.node.values.get("actions", 0) + 1

    def on_points(self, msg: MapPoints, key: str) -> None:
        with self.lock:
            self.tracker.add_points(self.cfg.fleet, msg.drone, msg.points, msg.episode, msg.sensor_origins)


class BusTrainerNode:
    """DQN learning from lock-step sims over the bus. The subscriptions only queue; one loop (``run``) gathers the
    live sims' steps, acts for all of them in one forward pass, sends their cmds, then learns."""

    def __init__(self, cfg: BusTrainingConfig):
        self.cfg = cfg
        self.n_actions = 5 if cfg.altitude_lock else 7
        self.bounds = cfg.area_bounds or SIM_DEFAULT_BOUNDS
        self.tracker = StreamTracker(tuple(cfg.fleets), tuple(cfg.drone), cfg.stall_timeout_s,
                                     observation=cfg.observation, bounds=tuple(self.bounds),
                                     n_actions=self.n_actions, max_steps=cfg.max_steps,
                                     safety=SafetyParams(descend_known_free=cfg.descend_known_free))
        # never drop: a full queue blocks the subscription's worker, then the bus (congestion Block)
        self.transitions: queue.Queue = queue.Queue(maxsize=cfg.queue_size)
        self.training = None  # the TrainingRun, made when the first step shows the network's shapes
        self.held: list = []  # steps that came before their own map/points batch: (since, fleet, drone, msg)

    def run(self) -> int:
        from .learner import Progress

        cfg = self.cfg
        with Node("trainer", cfg) as node:
            self.node = node
            self.cmds = _Cmds(node, cfg.seed + 1, self.n_actions)
            self.metrics = {f: node.publisher(keys.trainer_metrics(f)) for f in cfg.fleets}
            for fleet in cfg.fleets:
                node.subscribe(keys.step(fleet, "*"), Step, self.on_step, policy=FIFO, maxsize=cfg.queue_size)
                if cfg.observation == "explorer":
                    node.subscribe(keys.map_points(fleet), MapPoints, self.on_points, policy=FIFO,
                                   maxsize=cfg.queue_size)
            node.every(cfg.metrics_period_s, self.publish_metrics, name="metrics")
            node.ready()  # wired: heartbeats start (this loop replaces node.spin())
            log.info("training over the bus on fleets %s for %d steps", ",".join(cfg.fleets), cfg.total_steps)
            bar = Progress(cfg.total_steps, cfg.progress)
            while not node.stopping.is_set() and not self.round(bar):
                pass
            bar.close()
            if self.training is not None:
                self.training.finish()
                log.info("bus training done: %s", self.training.summary())
        return 0

    def on_step(self, msg: Step, key: str) -> None:
        fleet, drone, _ = keys.parse_drone_key(key)
        self.tracker.check(fleet, drone, msg)  # SchemaError: unknown drone or wrong map shape
        self.transitions.put((fleet, drone, msg))

    def on_points(self, msg: MapPoints, key: str) -> None:  # in the same queue: in order with the steps
        self.transitions.put((key.split("/")[1], msg.drone, msg))

    def round(self, bar) -> bool:
        """One round: the steps of every live sim (sent their cmds together) observed in one forward pass, their
        next cmds out together (the sims step in parallel as a vector env's envs do), then the gradient steps
        that fell due. True when training is done."""
        batch = _drain(self.transitions, 0.2 if not self.held else 0.05,
                       want=max(1, self.tracker.live() - len(self.held)), gather_s=GATHER_S)
        now = time.monotonic()
        # points first: a batch's map/points belong to its steps or earlier ones (lock-step), never later
        for fleet, drone, msg in batch:
            if isinstance(msg, MapPoints):
                self.tracker.add_points(fleet, drone, msg.points, msg.episode, msg.sensor_origins)
        steps = self.held + [(now, f, d, m) for f, d, m in batch if not isinstance(m, MapPoints)]
        self.held = []
        inputs, last_step, shapes = self._inputs(steps, now)
        if inputs and self.training is None:  # the network's shapes come from the first step
            self._start(inputs[0], shapes[inputs[0].stream])
        done = False
        if self.training is not None and inputs:
            # the cmds go out before the gradient steps that fell due: the sims step while the learner learns
            # (the same order as in-process: act, then learn; Learner.observe's docstring)
            learner = self.training.learner
            for stream, action in learner.observe(inputs, defer=True).items():
                self.tracker.sent(stream, self.cmds.send(*stream, action, last_step[stream]), time.monotonic())
            learner.learn()
            self.training.tick()
            bar.update(learner)
            done = learner.global_step >= self.cfg.total_steps
        for stream in self.tracker.stalled(now):
            log.warning("sim %s/%s stopped answering (no step for %.0f s); training goes on with %d others",
                        *stream, self.cfg.stall_timeout_s, self.tracker.live())
            if self.training is not None:
                self.training.learner.drop_stream(stream)
        return done

    def _inputs(self, steps: list, now: float) -> tuple[list, dict, dict]:
        """The steps ready to observe (a step whose map/points batch has not come waits up to POINTS_WAIT_S), with
        each stream's last step index and map shape."""
        tracker, inputs, last_step, shapes = self.tracker, [], {}, {}
        for since, fleet, drone, msg in steps:
            if tracker.points_missing(fleet, drone, msg):
                if now - since < POINTS_WAIT_S:
                    tracker.points_held += since == now
                    self.held.append((since, fleet, drone, msg))
                    continue
                tracker.points_late += 1
                log.warning("step %d of %s/%s: its map/points batch did not come within %.1f s; observed "
                            "without it", msg.step, fleet, drone, POINTS_WAIT_S)
            inp = tracker.accept(fleet, drone, msg, now, self.bounds)
            if inp is None:
                self.cmds.resend(fleet, drone, tracker.last_cmd((fleet, drone)))
                continue
            inputs.append(inp)
            last_step[inp.stream] = msg.step
            shapes[inp.stream] = tuple(msg.density.shape)
        return inputs, last_step, shapes

    def _start(self, first, shape: tuple) -> None:
        from .checkpoint import policy_meta
        from .run import TrainingRun

        cfg, o = self.cfg, first.obs
        self.tracker.map_shape = shape
        td = tuple(o["topdown"].shape) if "topdown" in o else None
        meta = policy_meta(cfg, source="bus", map_shape=shape, n_actions=self.n_actions,
                           observation=cfg.observation, area_bounds=self.bounds, fleets=list(cfg.fleets))
        self.training = TrainingRun(cfg, shape, len(o["state"]), self.n_actions, meta, td, cfg.mask)

    def publish_metrics(self) -> None:
        if self.training is None:
            return
        L, tracker = self.training.learner, self.tracker
        m = TrainerMetrics(t=time.time(), seq=L.global_step, global_step=L.global_step,
                           episodes=len(L.episodes), epsilon=L.epsilon, steps_per_s=self.training.steps_per_s,
                           episode_reward=L.episodes[-1].reward if L.episodes else None, loss=L.last_loss,
                           values={"live_sims": tracker.live(), "stalls": tracker.stalls,
                                   "duplicates": tracker.duplicates, "queue": self.transitions.qsize(),
                                   "points_held": tracker.points_held, "points_late": tracker.points_late})
        for pub in self.metrics.values():
            pub.put(m)
        self.node.values.update(global_step=L.global_step, steps_per_s=round(self.training.steps_per_s, 2),
                                stalls=tracker.stalls, live_sims=tracker.live())


POINTS_WAIT_S = 1.0
"""How long a step waits for its own map/points batch (published just before it, decoded on another worker
thread) before it is observed without it and counted in ``points_late``: far above the ~ms they are apart."""

GATHER_S = 0.02
"""How long a batch waits for the other sims' steps: 20 ms, a few times a lock-step round trip on a loaded 2-core
machine (cmd → sim → processor → step is ~3 ms at p50, ~15 ms at p90 at load 13), far below a step's cost."""


def _drain(q: queue.Queue, timeout: float, most: int = 256, want: int = 1, gather_s: float = 0.0) -> list:
    """What is queued (waiting up to ``timeout`` for the first item); then, until ``want`` steps are in hand, up
    to ``gather_s`` longer for the rest."""
    try:
        out = [q.get(timeout=timeout)]
    except queue.Empty:
        return []
    end = time.monotonic() + gather_s
    while len(out) < most:
        try:
            out.append(q.get_nowait())
            continue
        except queue.Empty:
            pass
        left = end - time.monotonic()
        if left <= 0 or sum(isinstance(m, Step) for _, _, m in out) >= want:
            break
        try:
            out.append(q.get(timeout=left))
        except queue.Empty:
            break
    return out
