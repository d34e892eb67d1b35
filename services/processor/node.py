"""The processor's bus wiring: telemetry blocks + scans in, step + map points out, map/cloud answered.

Fleets are claimed before they are served (``sharding.py``): ``--fleet`` lists them (``*``: every
fleet seen), ``--shard I/M`` keeps a deterministic share of them, and a fleet another live processor
already serves is left alone, so several processors split N fleets and none is served twice.

Overload (issue 32): one subscription per fleet over every drone topic (a drone's telemetry and scans are handled
in the order they were sent), queued per drone (:class:`~aerotwin.common.runtime.LaneIntake`, served one message
per drone in turn), with a policy chosen for the data:

* a **mapping** fleet keeps the map current: at most ``--max-scans-per-drone`` scans of a drone wait (one more
  drops its oldest waiting scan) and a scan that waited ``--max-scan-age-s`` is not placed, unless it is the
  drone's newest waiting one: every drone's newest scan is placed. Telemetry is never dropped (a scan is placed
  with the pose before it), so every scan that is placed has its pose;
* a **training** fleet drops nothing (a learner needs every step): past ``--max-queue`` waiting the bus waits,
  and the lock-step sims, which wait for each step anyway, slow down with it.

Every scan not placed is counted (heartbeat ``dropped``, ``values`` ``dropped/{fleet}/count|age``). The queue
subscribes only to what other sessions publish, and the step publishers count only other sessions' subscribers:
the processor never hears its own steps. (It did: its wildcard covered its own steps, which made every mapping
step look listened to, so each scan also paid for observation maps nobody read, and those steps queued up behind
the scans; at a full queue the bus callback blocked, its own next step could not be delivered, and the scan thread
that was to drain the queue waited on it for ever — the freeze at 4,096 in issue 32.)

Latency at the scan rate (a VLP-16's 10 Hz, ~20k points a scan): a mapping fleet's observation maps are made only
while someone subscribes to the drone's steps (zenoh's matching status; a deployed policy), and a stored fleet's
records are fsynced in groups (group commit, ``store.py``), never one fsync per scan on the scan thread:

* ``--fsync-window-s W`` > 0 (the default, 0.2 s): the scan thread writes the record (so ``kill -9`` loses
  nothing published) and publishes at once; a sync thread fsyncs every record written so far each W seconds.
  A power loss can lose what was written in the last W seconds plus one fsync (points that may have been
  published). On the loaded 2-core machine an fsync before each publication put 250 ms into the p95 of the
  scan-to-points latency (a thread hop and the disk under the other services' writes).
* ``--fsync-window-s 0``: the scan thread writes and hands the outputs to a publishing thread (``Outbox``),
  which fsyncs every record written so far at once and then publishes those scans' map points and steps, in
  order: nothing is published before it is on the disk (as with one fsync per scan).

``map/cloud`` syncs before it answers either way. A training fleet (no store) publishes from the scan
thread."""

from __future__ import annotations

import logging
import threading
import time

from aerotwin.bus_schema import Scan, Telemetry, Trajectory, keys
from aerotwin.common.runtime import LaneIntake, Node, Publisher

from .config import ProcessorConfig
from .pipeline import Pipeline
from .sharding import FleetClaims, in_shard, parse_shard
from .store import Outbox, SyncTimer

log = logging.getLogger(__name__)

MATCHING_SETTLE_S = 2.0
"""A new step publisher counts as listened to this long (a trainer subscribed before the drone's first scan is
heard of only after a round trip to the router); a mapping fleet's first scans of a drone make maps meanwhile."""


class ProcessorNode:
    """One processor on the bus: the pipeline, the fleets it serves, their publishers and the group commit."""

    def __init__(self, node: Node, pipe: Pipeline, cfg: ProcessorConfig):
        self.node, self.pipe, self.cfg = node, pipe, cfg
        self.lock = threading.Lock()  # one pipeline; the subscription threads and the queryable share it
        self.fleets = list(dict.fromkeys(cfg.fleet)) or ["*"]
        self.shard = parse_shard(cfg.shard)
        self.points: dict[str, Publisher] = {}  # fleet -> its map points publisher
        self.steps: dict[str, Publisher] = {}  # step key -> its publisher
        self.declared: dict[str, float] = {}  # step key -> when its publisher was declared
        self.served: set[str] = set()
        self.serving = threading.Lock()  # serve() declares a fleet's outputs once
        self.placed = 0  # scans placed (given to the pipeline), all fleets
        self.claims = FleetClaims(node.session, node.instance)
        node.on_close(self.claims.close)
        group = bool(cfg.fsync and cfg.store)
        self.outbox = Outbox(pipe.sync) if group and cfg.fsync_window_s <= 0 else None
        if group and cfg.fsync_window_s > 0:
            SyncTimer(self.stored_fleets, pipe.sync, cfg.fsync_window_s, node.stopping)

    def start(self) -> None:
        """Every subscription first, then the claims (settle_s each): a fleet's first messages wait in its queue
        during the claims before it, instead of reaching no subscriber. Closers run last-registered first: the
        outbox drains before the stores close."""
        for fleet in self.fleets:
            # never the processor's own steps (remote_only): see the module docstring
            self.node.subscribe(keys.drone_all(fleet, "*"), None, self.on_message, policy=self.intake(),
                                name=fleet, remote_only=True)
        for fleet in self.fleets:
            if fleet != "*":
                self.owned(fleet)  # claim it now: a mapping fleet's map/cloud answers before its first scan
        self.node.on_close(self.pipe.close)
        if self.outbox is not None:
            self.node.on_close(self.outbox.close)
        self.node.values["map_points"] = self.pipe.map_size()
        log.info("serving fleets %s%s (%s), store %s; overload: %s", self.fleets,
                 f" shard {self.cfg.shard}" if self.cfg.shard else "", "training" if self.cfg.training else "mapping",
                 self.cfg.store or "none", self.policy)

    def intake(self) -> LaneIntake:
        """A fleet subscription's queue: one lane per drone; a mapping fleet's scans droppable (module docstring)."""
        c = self.cfg
        return LaneIntake(self.lane, self.droppable, c.max_scans_per_drone, c.max_scan_age_s, c.max_queue, self.policy,
                          ends_turn=lambda key: key.endswith("/scan"))

    @property
    def policy(self) -> str:
        c = self.cfg
        if c.training:
            return "back-pressure, nothing dropped (lock-step training: every step is learned from)"
        return (f"keep the map current: a drone's oldest waiting scans dropped past {c.max_scans_per_drone} waiting "
                f"or {c.max_scan_age_s:g} s old, its newest always placed, telemetry never dropped")

    @staticmethod
    def lane(key: str) -> tuple[str, str] | None:
        """A message's queue: its drone's; None for the topics skipped unread (the trainer's cmds; steps)."""
        try:
            fleet, drone, topic = keys.parse_drone_key(key)
        except keys.KeyError_:
            return None
        if topic in ("step", "cmd"):
            return None
        return fleet, drone

    def droppable(self, key: str) -> bool:
        return not self.cfg.training and key.endswith("/scan")

    # ------------------------------------------------------------------ fleets
    def owned(self, fleet: str) -> bool:
        """Serve this fleet? Named (or '*'), in our shard, and claimed by no live processor before us."""
        if fleet in self.served:
            return True
        if ("*" not in self.fleets and fleet not in self.fleets) or not in_shard(fleet, self.shard):
            return False
        if not self.claims.claim(fleet):
            self.node.values["fleets_refused"] = len(self.claims.refused)
            return False
        self.serve(fleet)
        return True

    def serve(self, fleet: str) -> None:
        """Declare a fleet's outputs once: map points never dropped (recon and the viewer build on them), and the
        map/cloud queryable. The start-up claims and the subscription threads may both get here."""
        with self.serving:
            if fleet in self.served:
                return
            self.points[fleet] = self.node.publisher(keys.map_points(fleet), block=True)
            self.node.queryable(keys.map_cloud(fleet), lambda key, params, fleet=fleet: self.cloud(fleet))
            with self.lock:
                self.pipe.fleet(fleet)  # a mapping fleet's map is recovered from its store now
            self.served.add(fleet)  # last: on_message reads points[fleet] once the fleet is in here
            self.node.values["fleets_served"] = ",".join(sorted(self.served))

    def cloud(self, fleet: str) -> list:
        with self.lock:
            chunks = list(self.pipe.cloud(fleet, self.cfg.cloud_chunk))
        self.pipe.sync(fleet)  # every point it answers is on the disk, as every point published is
        return chunks

    def stored_fleets(self) -> list[str]:
        with self.lock:
            return [f for f in self.pipe.fleets if self.pipe.stored(f)]

    def step_pub(self, fleet: str, drone: str) -> Publisher:
        k = keys.step(fleet, drone)
        if k not in self.steps:
            # the trainer waits on it: no batching; remote_only: matching counts only other sessions' subscribers
            self.steps[k] = self.node.publisher(k, block=True, express=True, remote_only=True)
            self.declared[k] = time.monotonic()
        return self.steps[k]

    def listened(self, pub: Publisher) -> bool:
        """Someone subscribes to these steps, or the publisher is too new to know yet (zenoh learns the matching
        subscribers from the router a round trip after the declaration)."""
        return time.monotonic() - self.declared[pub.key] < MATCHING_SETTLE_S or pub.matching

    # ------------------------------------------------------------------ input, in each drone's order
    def on_message(self, payload: bytes, key: str) -> None:
        fleet, drone, topic = keys.parse_drone_key(key)
        if not self.owned(fleet):  # another processor's fleet
            return
        if topic == "telemetry":
            self.on_telemetry(fleet, drone, Telemetry.decode(payload))
        elif topic == "scan":
            self.on_scan(fleet, drone, Scan.decode(payload))
        elif topic == "trajectory":
            self.on_trajectory(fleet, drone, Trajectory.decode(payload))

    def on_telemetry(self, fleet: str, drone: str, msg: Telemetry) -> None:
        with self.lock:
            self.pipe.on_telemetry(fleet, drone, msg)

    def on_scan(self, fleet: str, drone: str, msg: Scan) -> None:
        sp = self.step_pub(fleet, drone)
        with self.lock:
            # a mapping fleet's maps only for a listener (a trainer is routed before it asks for steps)
            res = self.pipe.on_scan(fleet, drone, msg, observe=self.cfg.training or self.listened(sp))
            self.placed += 1
            self.node.values.update(map_points=self.pipe.map_size(), scans_placed=self.placed,
                                    **{f"bad/{k}": v for k, v in self.pipe.bad.items()})
            stored = self.outbox is not None and self.pipe.stored(fleet)
        # Written to the store already: publish the points, then the step (outside the lock, so that a congested
        # link never stalls a map/cloud query; this thread, or the outbox, keeps the order).
        if stored:
            self.outbox.put((fleet, self.points[fleet], res.map_points, sp, res.step))  # after the group's fsync
            return
        if res.map_points is not None:
            self.points[fleet].put(res.map_points)
        if res.step is not None:
            sp.put(res.step)

    def on_trajectory(self, fleet: str, drone: str, msg: Trajectory) -> None:
        """The field SLAM corrected the past: re-place the drone's points and send them again."""
        with self.lock:
            chunks = self.pipe.on_trajectory(fleet, drone, msg, self.cfg.cloud_chunk)
            self.node.values.update(map_points=self.pipe.map_size(), trajectories=self.pipe.seq["trajectories"])
            stored = self.outbox is not None and self.pipe.stored(fleet)
        for mp in chunks:
            if stored:
                self.outbox.put((fleet, self.points[fleet], mp, None, None))  # after the correction's fsync
            else:
                self.points[fleet].put(mp)


def run(cfg: ProcessorConfig) -> int:
    if cfg.store:  # beside the map it keeps: how it was made (STORE/config.json, read back by read_resolved)
        try:
            cfg.write_resolved(cfg.store)
        except OSError as e:  # a full disk: the store says so at each append and catches up; the map goes on
            log.error("store %s: the resolved configuration was not written (%s)", cfg.store, e)
    pipe = Pipeline(cfg.exploration(), cfg.kalman(), training=cfg.training, store_dir=cfg.store or None,
                    fsync=cfg.fsync, episode_steps=cfg.episode_steps, done_on_collision=cfg.done_on_collision,
                    group_commit=bool(cfg.fsync and cfg.store))
    pipe.warm_up()  # before the heartbeat says we serve: the first scan is processed at the scan rate too
    with Node("processor", cfg) as node:
        ProcessorNode(node, pipe, cfg).start()
        node.spin()
    return 0
