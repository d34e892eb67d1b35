"""The processor's bus wiring: telemetry blocks + scans in, step + map points out, map/cloud answered.

Fleets are claimed before they are served (``sharding.py``): ``--fleet`` lists them (``*``: every
fleet seen), ``--shard I/M`` keeps a deterministic share of them, and a fleet another live processor
already serves is left alone, so several processors split N fleets and none is served twice."""

from __future__ import annotations

import logging
import threading

from aerotwin.bus_schema import Scan, Telemetry, keys
from aerotwin.common.runtime import FIFO, Node

from .config import ProcessorConfig
from .pipeline import Pipeline
from .sharding import FleetClaims, in_shard, parse_shard

log = logging.getLogger(__name__)


def run(cfg: ProcessorConfig) -> int:
    pipe = Pipeline(cfg.exploration(), cfg.kalman(), training=cfg.training, store_dir=cfg.store or None,
                    fsync=cfg.fsync, episode_steps=cfg.episode_steps, done_on_collision=cfg.done_on_collision)
    lock = threading.Lock()  # one pipeline, several subscription threads and the queryable
    fleets = list(dict.fromkeys(cfg.fleet)) or ["*"]
    shard = parse_shard(cfg.shard)
    with Node("processor", cfg) as node:
        steps: dict[str, object] = {}
        points: dict[str, object] = {}
        served: set[str] = set()
        claims = FleetClaims(node.session, node.instance)
        node.on_close(claims.close)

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
            and the map/cloud queryable."""
            if fleet in served:
                return
            served.add(fleet)
            node.values["fleets_served"] = ",".join(sorted(served))
            points[fleet] = node.publisher(keys.map_points(fleet), block=True)
            node.queryable(keys.map_cloud(fleet), lambda key, params, fleet=fleet: cloud(fleet))
            with lock:
                pipe.fleet(fleet)  # a mapping fleet's map is recovered from its store now

        def cloud(fleet: str):
            with lock:
                return list(pipe.cloud(fleet, cfg.cloud_chunk))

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
                with lock:
                    res = pipe.on_scan(fleet, drone, msg)  # writes a mapping fleet's new points to its store
                    node.values.update(map_points=pipe.map_size(), **{f"bad/{k}": v for k, v in pipe.bad.items()})
                # In the store already: publish the points, then the step (outside the lock, so that a
                # congested link never stalls a map/cloud query; this thread keeps the fleet's order).
                if res.map_points is not None:
                    points[fleet].put(res.map_points)
                step_pub(fleet, drone).put(res.step)

        def step_pub(fleet: str, drone: str):
            k = keys.step(fleet, drone)
            if k not in steps:
                steps[k] = node.publisher(k, block=True, express=True)  # the trainer waits on it: no batching
            return steps[k]

        for fleet in fleets:
            if fleet != "*":
                owned(fleet)  # claim it now: a mapping fleet's map/cloud answers before its first scan
            # One FIFO subscription per fleet over all drone topics, so that a drone's telemetry and scans
            # are handled in the order they were sent (the Kalman pose of a scan needs the telemetry before
            # it); never drop: every scan must give a step. Step and cmd topics, and fleets another
            # processor serves, are skipped unread (by key, before any decoding).
            node.subscribe(keys.drone_all(fleet, "*"), None, on_message, policy=FIFO, maxsize=4096)
        node.on_close(pipe.close)
        node.values["map_points"] = pipe.map_size()
        log.info("serving fleets %s%s (%s), store %s", fleets, f" shard {cfg.shard}" if cfg.shard else "",
                 "training" if cfg.training else "mapping", cfg.store or "none")
        node.spin()
    return 0
