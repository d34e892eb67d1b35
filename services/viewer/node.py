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
    return ViewerNode(cfg).run()


class ViewerNode:
    """The live twin's page: the subscriptions file what they receive into :class:`Twin` under one lock, a
    ``points`` thread batches map points into scene updates, and a timer renders the page."""

    def __init__(self, cfg: ViewerConfig):
        self.cfg = cfg
        log.info("decimation seed %d", cfg.seed)
        self.twin = Twin(tile_size=cfg.tile_size, point_budget=cfg.point_budget, chunks_per_tile=cfg.chunks_per_tile,
                         height_range=tuple(cfg.height_range), color_by=cfg.color_by,
                         trajectory_step=cfg.trajectory_step, trajectory_len=cfg.trajectory_len,
                         rng=np.random.default_rng(cfg.seed), footprint=tuple(cfg.footprint),
                         coverage_cell=cfg.coverage_cell, per_episode=cfg.per_episode, held_points=cfg.held_points)
        self.page = Page(cfg.host, cfg.port, cfg.point_size, footprint=tuple(cfg.footprint),
                         height_range=tuple(cfg.height_range))
        self.page.color_dd.value = cfg.color_by
        log.info("viewer page on http://%s:%d", "localhost" if cfg.host in ("0.0.0.0", "::") else cfg.host,
                 self.page.port)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.batcher = PointBatcher(max_points=500_000)
        self.mark = None  # the page's message mark right after the newest inbox node was queued
        self.fleets = ["*"] if "*" in cfg.fleet or not cfg.fleet else list(cfg.fleet)

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop.set())
        session = self._open()
        if session is None:
            self.page.close()
            return 0
        try:
            with Node(ViewerConfig.SERVICE, self.cfg, session=session) as node:
                self.node = node
                self.wire()
                while not self.stop.is_set() and not node.stopping.is_set():
                    node.spin(0.2)
        finally:
            session.close()
            self.page.close()
        return 0

    def _open(self):
        """The page comes up first and says so while the bus cannot be reached (a client with no router fails to
        open); None if stopped before a session opened."""
        while not self.stop.is_set():
            try:
                return open_session(self.cfg)
            except Exception as e:  # zenoh raises its own error type; any failure means "not yet"
                with self.lock:
                    self.page.render(self.twin, False, f"cannot open a zenoh session to "
                                     f"{self.cfg.connect or 'the network'} ({e})", time.monotonic(), self.cfg.stale_s)
                self.stop.wait(1.0)
        return None

    def wire(self) -> None:
        node = self.node
        threading.Thread(target=self.flush, name="points", daemon=True).start()
        for f in self.fleets:
            # FIFO, never dropped: map points are increments; one dropped is missing from the page for good.
            node.subscribe(keys.map_points(f), MapPoints, self.on_points, policy=FIFO, maxsize=64)
            # LATEST per key: a tile's new mesh replaces its previous version, so only the newest per tile matters.
            node.subscribe(keys.map_mesh(f), MeshTile, self.on_mesh, policy=LATEST)
            # LATEST per drone: 200 Hz, only the current pose is drawn; the trajectory is sampled from what arrives.
            node.subscribe(keys.telemetry(f), Telemetry, self.on_telemetry, policy=LATEST)
            # LATEST: the panel shows the current figures only.
            node.subscribe(keys.trainer_metrics(f), TrainerMetrics, self.on_metrics, policy=LATEST)
        # LATEST per service instance: the panel shows each one's latest counters and how old they are.
        node.subscribe(keys.ALL_HEALTH, Health, self.on_health, policy=LATEST)
        node.every(1.0 / self.cfg.render_hz, self.render, name="render")
        if self.cfg.query_cloud:
            self._fetch_in_background()
            # A lost router (or link) that comes back: what was published meanwhile never arrives; ask again.
            node.on_reconnect(self._fetch_in_background)

    # ------------------------------------------------------------------ subscriptions
    def on_points(self, msg: MapPoints, key: str) -> None:
        self.batcher.put(keys.parse_fleet_key(key)[0], key, msg)

    def on_mesh(self, msg: MeshTile, key: str) -> None:
        fleet, tile = keys.parse_mesh_key(key)
        with self.lock:
            self.page.apply([(fleet, op) for op in self.twin.add_mesh(fleet, tile, msg)])
        release_memory()  # a mesh tile is MBs: give back the heap the previous one's decoded arrays left

    def on_telemetry(self, msg: Telemetry, key: str) -> None:
        fleet, drone, _ = keys.parse_drone_key(key)
        with self.lock:
            self.twin.add_telemetry(fleet, drone, msg, time.monotonic())

    def on_metrics(self, msg: TrainerMetrics, key: str) -> None:
        with self.lock:
            self.twin.add_metrics(keys.parse_fleet_key(key)[0], msg, time.monotonic())

    def on_health(self, msg: Health, key: str) -> None:
        with self.lock:
            self.twin.add_health(msg, time.monotonic())

    # ------------------------------------------------------------------ map points → scene updates
    def flush(self) -> None:
        """Everything that queued up while the last update was being built goes out as one update: one message
        at a time while the viewer keeps up (lowest latency), bigger batches when it falls behind.

        Every few updates (or after 2 s) the inbox nodes are filed into their tiles, but only once every browser's
        stream has taken the newest of them: viser drops a node created and removed before it was sent, and
        its points would then reach the page only with the tile chunks, later. A page that stays behind for
        INBOX_HARD_CAP nodes gets them filed anyway (its node count stays bounded)."""
        twin, page = self.twin, self.page
        while not self.node.stopping.is_set():
            with self.lock:
                waiting = twin.inbox_nodes()
            held = waiting and not page.delivered(self.mark)
            batches = self.batcher.take(timeout=0.02 if held else 0.2)
            with self.lock:
                if page.delivered(self.mark) or twin.inbox_nodes() >= INBOX_HARD_CAP:
                    page.apply(twin.commit_due(time.monotonic()))
            while batches:
                n = self.update(*batches.popitem())  # popped: the payloads are freed once it is done
                if n >= 100_000:
                    release_memory()
            self.batcher.done()

    def update(self, fleet: str, items: list) -> int:
        """File one fleet's queued map updates as few scene updates as their order allows; returns the points."""
        twin, page = self.twin, self.page
        prepared: list = []
        done = 0

        def file_prepared() -> int:  # what came before a drop goes out before it
            if not prepared:
                return 0
            page.apply([(fleet, op) for op in twin.add_prepared(fleet, prepared, time.monotonic())])
            n = sum(len(p) for p, _ in prepared)
            prepared.clear()
            return n

        with self.lock:
            for key, msg in items:
                if msg.replace:  # a trajectory correction moved the drone's points
                    done += file_prepared()
                    try:
                        page.apply([(fleet, op) for op in twin.replace_points(fleet, msg)])
                        done += len(msg.points)
                    except SchemaError as e:
                        self.node.reject(key, "map points", str(e))
                    continue
                reset = twin.episode_change(fleet, msg)
                if reset:  # the drone's earlier episode leaves the page before the new one's points arrive
                    done += file_prepared()
                    page.apply([(fleet, op) for op in reset])
                try:
                    prepared.append(twin.prepare_points(fleet, msg))
                except SchemaError as e:
                    self.node.reject(key, "map points", str(e))
            done += file_prepared()
            self.mark = page.mark()
        return done

    # ------------------------------------------------------------------ the page
    def link_up(self) -> bool:
        info = self.node.session.info
        return self.cfg.mode == "router" or bool(list(info.routers_zid())) or bool(list(info.peers_zid()))

    def render(self) -> None:
        twin, page = self.twin, self.page
        asked = page.take_pending()
        now = time.monotonic()
        with self.lock:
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
            ok, why = twin.bus_status(now, self.link_up(), self.cfg.stale_s, (ViewerConfig.SERVICE, self.node.instance))
            page.render(twin, ok, why, now, self.cfg.stale_s, fit=asked.get("fit"))
            self.node.values.update(twin.stats(), bus_ok=int(ok), clients=page.clients(),
                                    points_waiting=self.batcher.waiting)

    # ------------------------------------------------------------------ late join
    def _fetch_in_background(self) -> None:
        threading.Thread(target=self.fetch_state, name="cloud", daemon=True).start()

    def fetch_state(self) -> None:
        """What was made before this viewer started: the processor's map/cloud chunks and recon's newest mesh tiles,
        from their queryables (replies keep their key, so one wildcard query serves every fleet).

        The answer overlaps what arrives live meanwhile (and, after a reconnect, what came before the outage):
        points already held are dropped until a while after the answer was filed, so every map point is counted
        and drawn once."""
        with self.lock:
            self.twin.expect_overlap(time.monotonic() + 3600.0)
        for f in self.fleets:
            self._file(self.node.query(keys.map_cloud(f), MapPoints, timeout=10.0, with_keys=True), self.on_points)
        self.batcher.drained(timeout=60.0)
        with self.lock:
            self.twin.dedupe_until = 0.0
            self.twin.expect_overlap(time.monotonic() + OVERLAP_S)
        for f in self.fleets:
            self._file(self.node.query(keys.map_mesh(f, "*"), MeshTile, timeout=10.0, with_keys=True), self.on_mesh)

    @staticmethod
    def _file(replies: list, handler) -> None:
        for key, msg in replies:
            handler(msg, key)
        log.info("late join: %d %s replies", len(replies), type(replies[0][1]).__name__ if replies else "")
