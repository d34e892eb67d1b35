"""The processor's bus wiring: telemetry + scans in, step + map points out, map/cloud answered."""

from __future__ import annotations

import logging
import threading

from aerotwin.bus_schema import Scan, Telemetry, keys
from aerotwin.common.runtime import FIFO, Node

from .config import ProcessorConfig
from .pipeline import Pipeline

log = logging.getLogger(__name__)


def run(cfg: ProcessorConfig) -> int:
    pipe = Pipeline(cfg.exploration(), cfg.kalman(), training=cfg.training, store_dir=cfg.store or None,
                    fsync=cfg.fsync, episode_steps=cfg.episode_steps, done_on_collision=cfg.done_on_collision)
    lock = threading.Lock()  # one pipeline, several subscription threads and the queryable
    fleets = list(dict.fromkeys(cfg.fleet)) or ["*"]
    with Node("processor", cfg) as node:
        steps: dict[str, object] = {}
        points: dict[str, object] = {}
        served: set[str] = set()

        def serve(fleet: str) -> None:
            """Declare a fleet's outputs once: map points never dropped (recon and the viewer build on them),
            and the map/cloud queryable."""
            if fleet in served:
                return
            served.add(fleet)
            points[fleet] = node.publisher(keys.map_points(fleet), block=True)
            node.queryable(keys.map_cloud(fleet), lambda key, params, fleet=fleet: cloud(fleet))
            with lock:
                pipe.fleet(fleet)  # a mapping fleet's map is recovered from its store now

        def cloud(fleet: str):
            with lock:
                return list(pipe.cloud(fleet, cfg.cloud_chunk))

        def on_message(payload: bytes, key: str) -> None:
            fleet, drone, topic = keys.parse_drone_key(key)
            if topic == "telemetry":
                msg = Telemetry.decode(payload)
                with lock:
                    pipe.on_telemetry(fleet, drone, msg)
            elif topic == "scan":
                msg = Scan.decode(payload)
                serve(fleet)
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
                steps[k] = node.publisher(k, block=True)
            return steps[k]

        for fleet in fleets:
            if fleet != "*":
                serve(fleet)
            # One FIFO subscription per fleet over all drone topics, so that a drone's telemetry and scans
            # are handled in the order they were sent (the Kalman pose of a scan needs the telemetry before
            # it); never drop: every scan must give a step. Our own step and cmd topics are skipped unread.
            node.subscribe(keys.drone_all(fleet, "*"), None,
                           lambda payload, key: on_message(payload, key) if not key.endswith(("/step", "/cmd"))
                           else None, policy=FIFO, maxsize=4096)
        node.on_close(pipe.close)
        node.values["map_points"] = pipe.map_size()
        log.info("serving fleets %s (%s), store %s", fleets, "training" if cfg.training else "mapping",
                 cfg.store or "none")
        node.spin()
    return 0
