"""The sim on the bus: telemetry and scans out, cmds in (bus wiring only; the core is simulator.py).

Each step publishes one telemetry block (the K samples of its motion, arrays over K) and then its
scan. Lock-step (training, deployed policies): the first scan of episode 1 goes out at start, then one
step per cmd; with no cmd for ``republish_s`` the latest scan is re-published unchanged (same seq,
so consumers can tell), after the telemetry sample at its capture time, for late joiners.
Free-running (mapping): one step per 1/rate s with the latest cmd's action, hover when none came.
A reset cmd starts a new episode at once.

A lock-step action cmd asks for the next step: ``cmd.step`` = the current step index + 1 (the step
the action produces). Bad cmds (undecodable, an action outside 0..6, an out-of-order step) are
rejected with one log line and counted; a resent cmd (``cmd.step`` = the current index, or a reset
with the seed that started the current, still unstepped episode) is ignored and counted as
``duplicate_cmds``. Neither moves the drone, so an episode never desynchronises.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from aerotwin.bus_schema import ACTIONS, Cmd, Scan, SchemaError, Telemetry, keys
from aerotwin.common.runtime import FIFO, Node

from .config import SimConfig
from .drone import HOVER
from .simulator import Frame, LidarScanner, Simulator, make_simulator

log = logging.getLogger(__name__)


class SimNode:
    def __init__(self, node: Node, sim: Simulator, cfg: SimConfig):
        self.node, self.sim, self.cfg = node, sim, cfg
        self.lock = threading.Lock()
        self.geo = tuple(cfg.geo_zero)
        self.mount = (sim.lidar.mount_offset, sim.lidar.mount_rpy)
        self.tel_seq = self.scan_seq = 0
        self.last_scan: bytes | None = None
        self.last_tel: bytes | None = None
        self.last_put = time.monotonic()
        self.pending: int | None = None  # free-running: the latest cmd's action
        self.last_reset_seed: int | None = None
        # Telemetry precedes the scan it places; both block rather than drop: the processor needs the pose at capture.
        self.tel_pub = node.publisher(keys.telemetry(cfg.fleet, cfg.drone), block=True, express=True)
        self.scan_pub = node.publisher(keys.scan(cfg.fleet, cfg.drone), block=True, express=True)
        self.mapping = MappingStream(node, sim, cfg) if cfg.map_lidar else None
        if self.mapping is not None:  # the same telemetry, byte for byte, places the mapping scans too
            self.tel_pub = Tee(self.tel_pub, self.mapping.tel_pub)
        with self.lock:
            first = sim.reset(seed=cfg.seed)
            # Every cmd is one RL step: FIFO, never dropped, in order. Declared before the first scan goes
            # out, so whoever answers that scan at once finds the subscriber already routed.
            node.subscribe(keys.cmd(cfg.fleet, cfg.drone), Cmd, self.on_cmd, policy=FIFO)
            self._publish(first)
        if cfg.run == "free":
            node.every(1.0 / cfg.rate, self.tick, name="sim-free-run")
        else:
            node.every(0.25, self.watchdog, name="sim-republish")

    # -- publishing
    def _publish(self, frame: Frame) -> None:
        eval_, tel = self.cfg.eval_truth, frame.telemetry
        # one telemetry block per step: the motion's K samples (200 Hz of sim time) as arrays in one message
        self.last_tel = Telemetry(t=float(tel.t[-1]), seq=self.tel_seq, times=tel.t, position=tel.position,
                                  attitude=tel.attitude, velocity=tel.velocity, fix=self.sim.noise.fix,
                                  geo_zero=self.geo, eval_truth_position=tel.truth_position if eval_ else None).encode()
        self.tel_pub.put(self.last_tel)
        self.tel_seq += 1
        scan = Scan(t=frame.t, seq=self.scan_seq, points=frame.points, episode=frame.episode, step=frame.step,
                    mount_offset=self.mount[0], mount_rpy=self.mount[1], reset=frame.reset,
                    collision=frame.collision, eval_truth_pose=frame.truth_pose if eval_ else None,
                    ranges=frame.ranges)
        self.scan_seq += 1
        self.last_scan = scan.encode()
        self.scan_pub.put(self.last_scan)
        if self.mapping is not None:
            self.mapping.publish(frame)
        self.last_put = time.monotonic()
        self.node.values.update(episode=frame.episode, step=frame.step, scans=self.scan_seq,
                                points=int(len(frame.points)))

    def _advance(self, action: int) -> None:
        """One step (or, past the episode cap, a new episode). Caller holds the lock."""
        cap = self.cfg.episode_steps
        if cap > 0 and self.sim.step_index >= cap:
            self._publish(self.sim.reset())
            return
        self._publish(self.sim.step(action)[1])

    # -- cmds
    def on_cmd(self, cmd: Cmd, key: str) -> None:
        if cmd.reset:
            with self.lock:
                if cmd.seed is not None and cmd.seed == self.last_reset_seed and self.sim.step_index == 0:
                    self._duplicate(cmd)  # a resent reset this episode already answered
                    return
                log.info("reset cmd: episode %d starts", self.sim.episode + 1)
                self.last_reset_seed = cmd.seed
                self._publish(self.sim.reset(seed=cmd.seed))
                self.pending = None
            return
        if not 0 <= cmd.action < len(ACTIONS):
            raise SchemaError(f"Cmd.action: {cmd.action} is not an action 0..{len(ACTIONS) - 1} {ACTIONS}")
        with self.lock:
            if self.cfg.run == "free":
                self.pending = cmd.action
                return
            now = self.sim.step_index
            if cmd.step == now:  # the cmd that produced the current scan, resent: already done
                self._duplicate(cmd)
                return
            if cmd.step != now + 1:
                raise SchemaError(f"Cmd.step: {cmd.step} is out of order; the episode is at step {now}, "
                                  f"so the next cmd asks for step {now + 1}")
            self._advance(cmd.action)

    def _duplicate(self, cmd: Cmd) -> None:
        """Not bad input (a trainer resends when a step looked lost) and not a new step: count, ignore.
        Re-publishing here would loop with a trainer that resends on every repeated scan."""
        self.node.values["duplicate_cmds"] = self.node.values.get("duplicate_cmds", 0) + 1
        log.debug("duplicate cmd (step %d, reset %s) ignored", cmd.step, cmd.reset)

    def tick(self) -> None:
        with self.lock:
            action, self.pending = (HOVER if self.pending is None else self.pending), None
            self._advance(action)

    def watchdog(self) -> None:
        with self.lock:
            if self.last_scan is not None and time.monotonic() - self.last_put > self.cfg.republish_s:
                log.info("no cmd for %.1f s: re-publishing the scan of step %d (and its pose)", self.cfg.republish_s,
                         self.sim.step_index)
                self.tel_pub.put(self.last_tel)  # a late joiner needs the pose at capture to place the scan
                self.scan_pub.put(self.last_scan)
                self.last_put = time.monotonic()


class Tee:
    """Two publishers as one: each payload goes to both (the telemetry of the policy's and the twin's fleets)."""

    def __init__(self, *pubs):
        self.pubs = pubs

    def put(self, payload) -> None:
        for p in self.pubs:
            p.put(payload)


class MappingStream:
    """A second LiDAR (``--map-lidar``) cast at each step's pose and published on ``--map-fleet``: the twin maps
    with a mapping sensor while the policy's scans stay those it was trained with. Its own noise generator, so
    the policy's stream draws exactly what it would without it."""

    def __init__(self, node: Node, sim: Simulator, cfg: SimConfig):
        from aerotwin.core.lidar import preset

        if not cfg.map_fleet or cfg.map_fleet == cfg.fleet:
            raise ValueError("--map-lidar needs its own --map-fleet (one fleet, one map)")
        self.scanner = LidarScanner(sim, preset(cfg.map_lidar))
        self.rng = np.random.default_rng([cfg.seed, 1])
        lid = self.scanner.lidar
        self.mount = (lid.mount_offset, lid.mount_rpy)
        self.seq = 0
        # Block, as the primary stream: the twin's processor needs every scan with the pose before it.
        self.tel_pub = node.publisher(keys.telemetry(cfg.map_fleet, cfg.drone), block=True)
        self.scan_pub = node.publisher(keys.scan(cfg.map_fleet, cfg.drone), block=True)

    def publish(self, frame: Frame) -> None:
        self.scan_pub.put(Scan(t=frame.t, seq=self.seq, points=self.scanner.scan(self.rng), episode=frame.episode,
                               step=frame.step, mount_offset=self.mount[0], mount_rpy=self.mount[1],
                               reset=frame.reset, collision=frame.collision))
        self.seq += 1


def run(cfg: SimConfig) -> int:
    log.info("sim %s/%s: city seed %d%s, lidar %s, noise %s, %s, seed %d", cfg.fleet, cfg.drone, cfg.city_seed,
             f" ({cfg.city_file})" if cfg.city_file else "", cfg.lidar, cfg.noise, cfg.run, cfg.seed)
    g = cfg.geo_zero
    if len(g) != 3 or abs(g[0]) > 90 or abs(g[1]) > 180:
        log.error("--geo-zero %s is not lat,lon,h (WGS84 degrees, degrees, metres)", g)
        return 2
    if cfg.run == "free" and not cfg.rate > 0:
        log.error("--rate %s: free-running needs a positive rate", cfg.rate)
        return 2
    sim = make_simulator(cfg.city_seed, cfg.city_file, cfg.city_size, cfg.lidar, cfg.noise, cfg.c_step, cfg.speed,
                         cfg.radius, cfg.telemetry_hz, cfg.seed, cfg.altitude_lock, cfg.ray_threads, tuple(g),
                         start_altitude=tuple(cfg.start_altitude), rangers=cfg.rangers)
    if cfg.export_city:
        path = sim.city.export_ply(cfg.export_city)
        log.info("city mesh written to %s (%d triangles)", path, len(sim.city.triangles))
        sim.close()
        return 0
    try:
        with Node("sim", cfg) as node:
            SimNode(node, sim, cfg)
            node.spin()
    finally:
        sim.close()
    return 0
