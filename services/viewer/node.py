"""The viewer's bus wiring: subscriptions → :class:`Twin` (under one lock) → :class:`Page`. No math here."""

from __future__ import annotations

import logging
import signal
import threading
import time

import numpy as np

from aerotwin.bus_schema import Health, MapPoints, MeshTile, SchemaError, Telemetry, TrainerMetrics, keys
from aerotwin.common.bus import open_session
from aerotwin.common.runtime import FIFO, LATEST, Node

from .batch import PointBatcher, release_memory
from .config import ViewerConfig
from .scene import Page
from .twin import Twin

log = logging.getLogger(__name__)

OVERLAP_S = 10.0
"""After a map/cloud answer is filed, live map points are still checked against those held this long: the
processor's map holds a scan's points a moment before their map-points message goes out (after the disk)."""

INBOX_HARD_CAP = 40
"""Inbox nodes filed into their tiles even while a browser has not taken the newest yet (a page far behind)."""


def run(cfg: ViewerConfig) -> int:
    log.info("decimation seed %d", cfg.seed)
    twin = Twin(tile_size=cfg.tile_size, point_budget=cfg.point_budget, chunks_per_tile=cfg.chunks_per_tile,
                height_range=tuple(cfg.height_range), color_by=cfg.color_by, trajectory_step=cfg.trajectory_step,
                trajectory_len=cfg.trajectory_len, rng=np.random.default_rng(cfg.seed),
                footprint=tuple(cfg.footprint), coverage_cell=cfg.coverage_cell, per_episode=cfg.per_episode)
    page = Page(cfg.host, cfg.port, cfg.point_size, footprint=tuple(cfg.footprint),
                height_range=tuple(cfg.height_range))
    page.color_dd.value = cfg.color_by
    log.info("viewer page on http://%s:%d", "localhost" if cfg.host in ("0.0.0.0", "::") else cfg.host, page.port)
    lock = threading.Lock()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    # The page comes up first and says so while the bus cannot be reached (a client with no router fails to open).
    session = None
    while session is None and not stop.is_set():
        try:
            session = open_session(cfg)
        except Exception as e:  # zenoh raises its own error type; any failure means "not yet"
            with lock:
                page.render(twin, False, f"cannot open a zenoh session to {cfg.connect or 'the network'} ({e})",
                            time.monotonic(), cfg.stale_s)
            stop.wait(1.0)
    if session is None:
        page.close()
        return 0
    try:
        with Node(ViewerConfig.SERVICE, cfg, session=session) as node:
            wire(node, cfg, twin, page, lock)
            while not stop.is_set() and not node.stopping.is_set():
                node.spin(0.2)
    finally:
        session.close()
        page.close()
    return 0


def wire(node: Node, cfg: ViewerConfig, twin: Twin, page: Page, lock: threading.Lock) -> None:
    me = (ViewerConfig.SERVICE, node.instance)

    batcher = PointBatcher(max_points=500_000)
    marks = [None]  # the page's message mark right after the newest inbox node was queued

    def on_points(msg: MapPoints, key: str) -> None:
        batcher.put(keys.parse_fleet_key(key)[0], key, msg)

    def update(fleet: str, items: list) -> int:
        """File one fleet's queued map updates as few scene updates as their order allows; returns the points."""
        with lock:
            prepared, done = [], [0]

            def file_prepared() -> None:  # what came before a drop goes out before it
                if prepared:
                    page.apply([(fleet, op) for op in twin.add_prepared(fleet, prepared, time.monotonic())])
                    done[0] += sum(len(p) for p, _ in prepared)
                    prepared.clear()

            for key, msg in items:
                if msg.replace:  # a trajectory correction moved the drone's points
                    file_prepared()
                    try:
                        page.apply([(fleet, op) for op in twin.replace_points(fleet, msg)])
                        done[0] += len(msg.points)
                    except SchemaError as e:
                        node.reject(key, "map points", str(e))
                    continue
                reset = twin.episode_change(fleet, msg)
                if reset:  # the drone's earlier episode leaves the page before the new one's points arrive
                    file_prepared()
                    page.apply([(fleet, op) for op in reset])
                try:
                    prepared.append(twin.prepare_points(fleet, msg))
                except SchemaError as e:
                    node.reject(key, "map points", str(e))
            file_prepared()
            marks[0] = page.mark()
        return done[0]

    def flush() -> None:
        """Everything that queued up while the last update was being built goes out as one update: one message
        at a time while the viewer keeps up (lowest latency), bigger batches when it falls behind.

        Every few updates (or after 2 s) the inbox nodes are filed into their tiles, but only once every browser's
        stream has taken the newest of them: viser drops a node created and removed before it was sent, and
        its points would then reach the page only with the tile chunks, later. A page that stays behind for
        INBOX_HARD_CAP nodes gets them filed anyway (its node count stays bounded)."""
        while not node.stopping.is_set():
            with lock:
                waiting = twin.inbox_nodes()
            held = waiting and not page.delivered(marks[0])
            batches = batcher.take(timeout=0.02 if held else 0.2)
            with lock:
                if page.delivered(marks[0]) or twin.inbox_nodes() >= INBOX_HARD_CAP:
                    page.apply(twin.commit_due(time.monotonic()))
            while batches:
                n = update(*batches.popitem())  # popped: the payloads are freed once it is done
                if n >= 100_000:
                    release_memory()
            batcher.done()

    threading.Thread(target=flush, name="points", daemon=True).start()

    def on_mesh(msg: MeshTile, key: str) -> None:
        fleet, tile = keys.parse_mesh_key(key)
        with lock:
            page.apply([(fleet, op) for op in twin.add_mesh(fleet, tile, msg)])

    def on_telemetry(msg: Telemetry, key: str) -> None:
        fleet, drone, _ = keys.parse_drone_key(key)
        with lock:
            twin.add_telemetry(fleet, drone, msg, time.monotonic())

    def on_metrics(msg: TrainerMetrics, key: str) -> None:
        with lock:
            twin.add_metrics(keys.parse_fleet_key(key)[0], msg, time.monotonic())

    def on_health(msg: Health, key: str) -> None:
        with lock:
            twin.add_health(msg, time.monotonic())

    fleets = ["*"] if "*" in cfg.fleet or not cfg.fleet else list(cfg.fleet)
    for f in fleets:
        # FIFO, never dropped: map points are increments; one dropped is missing from the page for good.
        node.subscribe(keys.map_points(f), MapPoints, on_points, policy=FIFO, maxsize=64)
        # LATEST per key: a tile's new mesh replaces its previous version, so only the newest per tile matters.
        node.subscribe(keys.map_mesh(f), MeshTile, on_mesh, policy=LATEST)
        # LATEST per drone: 200 Hz, only the current pose is drawn; the trajectory is sampled from what arrives.
        node.subscribe(keys.telemetry(f), Telemetry, on_telemetry, policy=LATEST)
        # LATEST: the panel shows the current figures only.
        node.subscribe(keys.trainer_metrics(f), TrainerMetrics, on_metrics, policy=LATEST)
    # LATEST per service instance: the panel shows each one's latest counters and how old they are.
    node.subscribe(keys.ALL_HEALTH, Health, on_health, policy=LATEST)

    def link_up() -> bool:
        info = node.session.info
        return cfg.mode == "router" or bool(list(info.routers_zid())) or bool(list(info.peers_zid()))

    def render() -> None:
        asked = page.take_pending()
        now = time.monotonic()
        with lock:
            ops = []
            if "color_by" in asked:
                ops += twin.set_color_by(asked["color_by"])
            if "meshes" in asked:
                ops += twin.set_meshes_replace_points(asked["meshes"])
            if "show_meshes" in asked:
                page.show_meshes(asked["show_meshes"])
            if "fleet" in asked:
                page.select_fleet(asked["fleet"])
            page.apply(ops)
            ok, why = twin.bus_status(now, link_up(), cfg.stale_s, me)
            page.render(twin, ok, why, now, cfg.stale_s, fit=asked.get("fit"))
            node.values.update(twin.stats(), bus_ok=int(ok), clients=page.clients(), points_waiting=batcher.waiting)

    node.every(1.0 / cfg.render_hz, render, name="render")
    if cfg.query_cloud:
        def fetch_state() -> None:
            # The answer overlaps what arrives live meanwhile (and, after a reconnect, what came before the
            # outage): points already held are dropped until a while after the answer was filed, so every map
            # point is counted and drawn once.
            with lock:
                twin.expect_overlap(time.monotonic() + 3600.0)
            fetch(node, [keys.map_cloud(f) for f in fleets], MapPoints, on_points)
            batcher.drained(timeout=60.0)
            with lock:
                twin.dedupe_until = 0.0
                twin.expect_overlap(time.monotonic() + OVERLAP_S)
            fetch(node, [keys.map_mesh(f, "*") for f in fleets], MeshTile, on_mesh)

        threading.Thread(target=fetch_state, name="cloud", daemon=True).start()
        # A lost router (or link) that comes back: what was published meanwhile never arrives; ask again.
        node.on_reconnect(lambda: threading.Thread(target=fetch_state, name="cloud", daemon=True).start())


def fetch(node: Node, selectors: list[str], msg_type, handler) -> None:
    """What was made before this viewer started: the processor's map/cloud chunks and recon's newest mesh tiles,
    from their queryables (replies keep their key, so one wildcard query serves every fleet)."""
    import zenoh

    for selector in selectors:
        try:
            replies = list(node.session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0))
        except Exception as e:
            log.warning("query %s failed: %s", selector, e)
            continue
        n = 0
        for reply in replies:
            if reply.ok is None:
                log.warning("query %s: error reply %r", selector, reply.err.payload.to_bytes()[:200])
                continue
            key = str(reply.ok.key_expr)
            try:
                handler(msg_type.decode(reply.ok.payload.to_bytes()), key)
                n += 1
            except SchemaError as e:
                node.reject(key, "query reply", str(e))
        log.info("%s: %d replies", selector, n)
