"""The processor's bus wiring: telemetry blocks + scans in, step + map points out, map/cloud answered.

Fleets are claimed before they are served (``sharding.py``): ``--fleet`` lists them (``*``: every
fleet seen), ``--shard I/M`` keeps a deterministic share of them, and a fleet another live processor
already serves is left alone, so several processors split N fleets and none is served twice.

Latency at the scan rate (a VLP-16's 10 Hz, ~20k points a scan): a mapping fleet's observation maps are made
only while someone subscribes to the drone's steps (zenoh's matching status; a deployed policy), and a
stored fleet's records are fsynced in groups (group commit), never one fsync per scan on the scan thread:

* ``--fsync-window-s W`` > 0 (the default, 0.2 s): the scan thread writes the record (so ``kill -9`` loses
  nothing published) and publishes at once; a sync thread fsyncs every record written so far each W seconds.
  A power loss can lose what was written in the last W seconds plus one fsync (points that may have been
  published). On the loaded 2-core machine an fsync before each publication put 250 ms into the p95 of the
  scan-to-points latency (a thread hop and the disk under the other services' writes).
* ``--fsync-window-s 0``: the scan thread writes and hands the outputs to a publishing thread (``Outbox``),
  which fsyncs every record written so far at once and then publishes those scans' map points and steps, in
  order: nothing is published before it is on the disk (as with one fsync per scan).

``map/cloud`` syncs before it answers either way. A training fleet (no store) publishes from the scan
thread, exactly as before."""

from __future__ import annotations

import logging
import queue
import threading
import time

from aerotwin.bus_schema import Scan, Telemetry, Trajectory, keys
from aerotwin.common.runtime import FIFO, Node

from .config import ProcessorConfig
from .pipeline import Pipeline
from .sharding import FleetClaims, in_shard, parse_shard

log = logging.getLogger(__name__)

MATCHING_SETTLE_S = 2.0
"""A new step publisher counts as listened to this long (a trainer subscribed before the drone's first scan is
heard of only after a round trip to the router); a mapping fleet's first scans of a drone make maps meanwhile."""


class Outbox:
    """Group commit for stored fleets: items (fleet, map points publisher, points, step publisher, step) queue
    up while the disk syncs; each round syncs the stores of the fleets in it once, then publishes every item
    in arrival order. Bounded: a scan thread that gets ``maxsize`` items ahead of the disk waits."""

    def __init__(self, pipe: Pipeline, stopping: threading.Event, maxsize: int = 256):
        self.pipe, self.stopping = pipe, stopping
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.thread = threading.Thread(target=self._run, name="outbox", daemon=True)
        self.thread.start()

    def put(self, item: tuple) -> None:
        self.q.put(item)

    def _run(self) -> None:
        while True:
            try:
                items = [self.q.get(timeout=0.2)]
            except queue.Empty:
                if self.stopping.is_set():
                    return
                continue
            while True:
                try:
                    items.append(self.q.get_nowait())
                except queue.Empty:
                    break
            self.publish(items)

    def publish(self, items: list[tuple]) -> None:
        for fleet in dict.fromkeys(it[0] for it in items):
            self.pipe.sync(fleet)  # a disk that refuses: the records wait in memory; the points go out anyway
        for _, points_pub, mp, step_pub, step in items:
            try:
                if mp is not None:
                    points_pub.put(mp)
                if step is not None:
                    step_pub.put(step)
            except Exception:  # a closed session at shutdown
                log.exception("publishing a stored fleet's points failed")

    def close(self) -> None:
        """Publish what is still queued (the node is closing)."""
        self.stopping.set()
        self.thread.join(timeout=5.0)
        items = []
        while True:
            try:
                items.append(self.q.get_nowait())
            except queue.Empty:
                break
        if items:
            self.publish(items)


def syncer(pipe: Pipeline, lock: threading.Lock, window_s: float, stopping: threading.Event) -> None:
    """The group commit of ``--fsync-window-s`` > 0: every stored fleet's records fsynced each ``window_s``."""
    while not stopping.wait(window_s):
        with lock:
            fleets = [f for f in pipe.fleets if pipe.stored(f)]
        for f in fleets:
            pipe.sync(f)  # outside the pipeline's lock: scans go on while the disk syncs


def run(cfg: ProcessorConfig) -> int:
    group = bool(cfg.fsync and cfg.store)
    pipe = Pipeline(cfg.exploration(), cfg.kalman(), training=cfg.training, store_dir=cfg.store or None,
                    fsync=cfg.fsync, episode_steps=cfg.episode_steps, done_on_collision=cfg.done_on_collision,
                    group_commit=group)
    pipe.warm_up()  # before the heartbeat says we serve: the first scan is processed at the scan rate too
    lock = threading.Lock()  # one pipeline, several subscription threads and the queryable
    fleets = list(dict.fromkeys(cfg.fleet)) or ["*"]
    shard = parse_shard(cfg.shard)
    with Node("processor", cfg) as node:
        steps: dict[str, object] = {}
        declared: dict[str, float] = {}  # step key -> when its publisher was declared
        points: dict[str, object] = {}
        served: set[str] = set()
        serving = threading.Lock()  # serve() declares a fleet's outputs once
        claims = FleetClaims(node.session, node.instance)
        node.on_close(claims.close)
        outbox = Outbox(pipe, threading.Event()) if group and cfg.fsync_window_s <= 0 else None
        if group and cfg.fsync_window_s > 0:
            threading.Thread(target=syncer, args=(pipe, lock, cfg.fsync_window_s, node.stopping), name="fsync",
                             daemon=True).start()

        def owned(fleet: str) -> bool:
            """Serve this fleet? Named (or '*'), in our shard, and claimed by no live processor before us."""
            if fleet in served:
                return True
            if ("*" not in fleets and fleet not in fleets) or not in_shard(fleet, shard):
                return False
            if not claims.claim(fleet):
                node.values["fleets_refused"] = len(claims.refused)
                return False
            serve(fleet)
            return True

        def serve(fleet: str) -> None:
            """Declare a fleet's outputs once: map points never dropped (recon and the viewer build on them),
            and the map/cloud queryable. The start-up loop and the subscription threads may both get here."""
            with serving:
                if fleet in served:
                    return
                points[fleet] = node.publisher(keys.map_points(fleet), block=True)
                node.queryable(keys.map_cloud(fleet), lambda key, params, fleet=fleet: cloud(fleet))
                with lock:
                    pipe.fleet(fleet)  # a mapping fleet's map is recovered from its store now
                served.add(fleet)  # last: on_message reads points[fleet] once the fleet is in here
                node.values["fleets_served"] = ",".join(sorted(served))

        def cloud(fleet: str):
            with lock:
                chunks = list(pipe.cloud(fleet, cfg.cloud_chunk))
            pipe.sync(fleet)  # every point it answers is on the disk, as every point published is
            return chunks

        def on_message(payload: bytes, key: str) -> None:
            fleet, drone, topic = keys.parse_drone_key(key)
            if topic in ("step", "cmd") or not owned(fleet):  # ours, the trainer's, or another processor's fleet
                return
            if topic == "telemetry":
                msg = Telemetry.decode(payload)
                with lock:
                    pipe.on_telemetry(fleet, drone, msg)
            elif topic == "scan":
                msg = Scan.decode(payload)
                sp = step_pub(fleet, drone)
                with lock:
                    # a mapping fleet's maps only for a listener (a trainer is routed before it asks for steps)
                    res = pipe.on_scan(fleet, drone, msg, observe=cfg.training or listened(sp))
                    node.values.update(map_points=pipe.map_size(), **{f"bad/{k}": v for k, v in pipe.bad.items()})
                    stored = outbox is not None and pipe.stored(fleet)
                # Written to the store already: publish the points, then the step (outside the lock, so that a
                # congested link never stalls a map/cloud query; this thread, or the outbox, keeps the order).
                if stored:
                    outbox.put((fleet, points[fleet], res.map_points, sp, res.step))  # after the group's fsync
                    return
                if res.map_points is not None:
                    points[fleet].put(res.map_points)
                if res.step is not None:
                    sp.put(res.step)
            elif topic == "trajectory":  # the field SLAM corrected the past: re-place the drone's points
                msg = Trajectory.decode(payload)
                with lock:
                    chunks = pipe.on_trajectory(fleet, drone, msg, cfg.cloud_chunk)
                    node.values.update(map_points=pipe.map_size(), trajectories=pipe.seq["trajectories"])
                    stored = outbox is not None and pipe.stored(fleet)
                for mp in chunks:
                    if stored:
                        outbox.put((fleet, points[fleet], mp, None, None))  # after the correction's fsync
                    else:
                        points[fleet].put(mp)

        def step_pub(fleet: str, drone: str):
            k = keys.step(fleet, drone)
            if k not in steps:
                steps[k] = node.publisher(k, block=True, express=True)  # the trainer waits on it: no batching
                declared[k] = time.monotonic()
            return steps[k]

        def listened(pub) -> bool:
            """Someone subscribes to these steps, or the publisher is too new to know yet (zenoh learns the
            matching subscribers from the router a round trip after the declaration)."""
            return time.monotonic() - declared[pub.key] < MATCHING_SETTLE_S or pub.matching

        for fleet in fleets:
            # One FIFO subscription per fleet over all drone topics, so that a drone's telemetry and scans
            # are handled in the order they were sent (the Kalman pose of a scan needs the telemetry before
            # it); never drop: every scan must give a step. Step and cmd topics, and fleets another
            # processor serves, are skipped unread (by key, before any decoding). Every subscription first,
            # then the claims (settle_s each): a fleet's first messages wait in its queue during the claims
            # before it, instead of reaching no subscriber.
            node.subscribe(keys.drone_all(fleet, "*"), None, on_message, policy=FIFO, maxsize=4096)
        for fleet in fleets:
            if fleet != "*":
                owned(fleet)  # claim it now: a mapping fleet's map/cloud answers before its first scan
        node.on_close(pipe.close)
        if outbox is not None:
            node.on_close(outbox.close)  # closers run last-registered first: the outbox drains before the stores close
        node.values["map_points"] = pipe.map_size()
        log.info("serving fleets %s%s (%s), store %s", fleets, f" shard {cfg.shard}" if cfg.shard else "",
                 "training" if cfg.training else "mapping", cfg.store or "none")
        node.spin()
    return 0
