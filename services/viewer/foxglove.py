"""``aerotwin foxglove``: the live twin for Foxglove, through Foxglove's own WebSocket server (``foxglove-sdk``).

The bridge is a bus node like the viewer: it subscribes to its fleets' map points, mesh tiles, telemetry,
scans, trajectories, trainer metrics and every heartbeat, turns them into Foxglove's well-known schemas
(``aerotwin.formats.foxglove``: the topic table is there) and logs them on the SDK's channels, which the
server sends to every client subscribed to them. Open ``ws://HOST:8765`` in Foxglove (Open connection →
Foxglove WebSocket); the 3D panel shows the map tiles, the meshes and the drones' frames as they come.

What a client that joins late sees: on start the bridge asks the processor for the whole map (``map/cloud``)
and recon for every tile's newest mesh (``map/mesh/*``), so it holds the current map; a client that
subscribes to a tile's topic gets that tile's whole cloud at the next flush.

Bounded, the slow client pays (docs/design.md §3.3): the SDK keeps ``--backlog`` messages per client and drops
the oldest when a client falls behind; the bus side never waits on a client. A map tile's message is the whole
tile, so a dropped one is superseded by that tile's next, and one tile per flush is sent again in turn
(round robin) so that a tile that stopped changing still reaches a client that lost its last message.

Several fleets (``--fleet a --fleet b``, or ``--fleet '*'`` for every fleet on the bus): the topics are already
per fleet (``/{fleet}/...``); the frames become ``{fleet}/map`` → ``{fleet}/drone/{d}`` → ``{fleet}/drone/{d}/lidar``,
one tree per fleet (each fleet's ENU is around its own geographic zero), so two fleets' ``drone/d0`` never collide.

``--ros2``: the same map and poses also as ROS 2 topics over rmw_zenoh on the bridge's own zenoh session
(:mod:`.ros2`), for ROS 2 nodes on the same router; ``--no-websocket`` leaves the Foxglove server out.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from aerotwin.bus_schema import (Health, MapPoints, MeshTile, Scan, SchemaError, Telemetry, TrainerMetrics, Trajectory,
                                 keys)
from aerotwin.bus_schema.keys import DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.common.runtime import FIFO, LATEST
from aerotwin.formats.tiles3d import TilesetParams
from aerotwin.formats import foxglove as fx

from .colors import drone_colors, height_colors
from .config import ViewerConfig
from .ros2 import RmwZenohNode, Ros2Twin

log = logging.getLogger(__name__)

_VIEWER = ViewerConfig()
LATCHED = (fx.SCENE_UPDATE, fx.POSES_IN_FRAME, fx.METRICS)
"""State, not events: the newest message of each bus key on these topics is sent again to a client that subscribes
(each mesh tile's SceneUpdate, each trajectory, the metrics); poses, scans and logs are live only."""
OVERLAP_S = 10.0
"""Live map points are checked against those held until this long after the map/cloud answer was filed (the
processor's map holds a scan's points a moment before their map-points message goes out): the viewer's rule."""


@dataclass
class FoxgloveConfig(ServiceConfig):
    """aerotwin foxglove: a Foxglove WebSocket server with the twin in Foxglove's well-known schemas."""

    SERVICE = "foxglove"

    fleet: list[str] = option([DEFAULT_FLEET], "the fleets to serve (repeatable or comma-separated; '*': every fleet "
                                               "on the bus); with one, its frames are `map`, `drone/{d}`; with "
                                               "several, `{fleet}/map`, `{fleet}/drone/{d}` (a tree per fleet)")
    port: int = option(8765, "WebSocket port: 8765 is Foxglove's default for a Foxglove WebSocket connection")
    host: str = option("0.0.0.0", "interface to listen on: all, so a laptop on the drone's network can connect")
    backlog: int = option(256, "messages queued per client before its oldest are dropped: ~10 s of a two-drone "
                               "stack's poses and scans; a slow client loses old updates, the bus never waits")
    flush_hz: float = option(4.0, "how often changed map tiles go out (each as its whole cloud): a 20 m tile grows "
                                  "by a scan's worth between flushes instead of one message per scan")
    tile_size: float = option(TilesetParams.point_tile_size, "edge of the square map tiles, m: recon's grid, so a "
                                                            "tile's points and its mesh are the same square")
    color_by: str = option(_VIEWER.color_by, "the points' rgba: the viewer's height ramp or drone palette",
                           choices=("height", "drone"))
    height_range: list[float] = option(list(_VIEWER.height_range), "heights (m) at the ends of the colour ramp "
                                                                    "(the viewer's)")
    mesh_as: str = option("triangles", "a mesh tile in Foxglove: a triangle list, the tile's GLB as a model "
                                       "primitive (needs pygltflib), or both", choices=fx.MESH_AS)
    scans: bool = option(True, "serve each drone's newest scan in its LiDAR frame (off: less CPU on a small host)")
    query_cloud: bool = option(True, "on start, fetch the whole map (map/cloud) and the newest mesh tiles, so a "
                                     "bridge started late serves what was mapped before it")
    websocket: bool = option(True, "serve Foxglove's WebSocket protocol on --port (off: ROS 2 only, with --ros2)")
    ros2: bool = option(False, "also publish the map, /tf, /tf_static and paths as ROS 2 topics over rmw_zenoh on "
                               "this zenoh session (a ROS 2 node with RMW_IMPLEMENTATION=rmw_zenoh_cpp on the same "
                               "router sees them); not on a secure bus (the ACL has no ROS keys)")
    ros_domain_id: int = option(0, "ROS 2 domain id of the rmw_zenoh keys (ROS_DOMAIN_ID of the ROS nodes)")
    ros_node: str = option("aerotwin", "the ROS 2 node name the topics are published by")
    ros_map_period: float = option(2.0, "seconds between whole-map PointCloud2 messages on /{fleet}/map while the "
                                        "map grows (each is all of it: ~14 bytes a point)")


class _Listener:
    """The SDK's server callbacks (its own threads): a client that subscribes to a map tile gets it again."""

    def __init__(self, bridge: "FoxgloveBridge"):
        self.bridge = bridge

    def on_subscribe(self, client, channel) -> None:
        log.debug("client %s subscribed to %s", client.id, channel.topic)
        self.bridge.resend(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None


class FoxgloveBridge:
    """The bus wiring of the bridge: subscriptions → :class:`~aerotwin.formats.foxglove.FoxgloveTwin` (under one
    lock) → the SDK's channels."""

    def __init__(self, node, cfg: FoxgloveConfig):
        import foxglove

        self.node, self.cfg, self._fg = node, cfg, foxglove
        self.fleets = list(dict.fromkeys(cfg.fleet)) or [DEFAULT_FLEET]
        lo, hi = (float(v) for v in cfg.height_range)
        colorize = ((lambda p, d: height_colors(p[:, 2], lo, hi)) if cfg.color_by == "height"
                    else (lambda p, d: drone_colors(d)))
        several = len(self.fleets) > 1 or any("*" in f for f in self.fleets)  # '*': every fleet on the bus
        self.twin = fx.FoxgloveTwin(tile_size=cfg.tile_size, colorize=colorize,
                                    trajectory_step=_VIEWER.trajectory_step, trajectory_len=_VIEWER.trajectory_len,
                                    fleet_frames=several, mesh_as=cfg.mesh_as)
        self.lock = threading.Lock()
        self.channels: dict[str, object] = {}
        self._tile_topics: dict[str, tuple[str, str]] = {}
        self.latched: dict[str, dict[str, fx.Out]] = {}  # topic -> bus key -> the newest state message from it
        self._rr = 0
        self.overlap_until = 0.0  # live points are deduplicated against the map/cloud answer until then
        self._seen: dict[tuple[str, str], set] = {}  # during the overlap: each tile's rows held, as bytes
        self.sent = 0
        self.context = foxglove.Context()
        self.server = None
        self.ros: Ros2Twin | None = None
        if cfg.ros2:
            self.ros = Ros2Twin(RmwZenohNode(node.session, cfg.ros_domain_id, cfg.ros_node), self.twin,
                                period_s=cfg.ros_map_period)
            log.info("ROS 2 over rmw_zenoh: domain %d, node /%s", cfg.ros_domain_id, cfg.ros_node)
        self.wire()  # first: a fleet that is no key chunk fails here (keys.KeyError_), before anything is served
        if cfg.websocket:
            self.server = foxglove.start_server(name=f"aerotwin {','.join(self.fleets)}", host=cfg.host,
                                                port=cfg.port, server_listener=_Listener(self),
                                                message_backlog_size=cfg.backlog, context=self.context)
            log.info("Foxglove WebSocket server on ws://%s:%d (fleets %s)",
                     "localhost" if cfg.host in ("0.0.0.0", "::") else cfg.host, self.server.port,
                     ", ".join(self.fleets))

    # -- bus
    def wire(self) -> None:
        node = self.node
        for f in self.fleets:
            # FIFO, never dropped: map points are increments; one lost is missing from its tile until a replace.
            node.subscribe(keys.map_points(f), MapPoints, self.on_points, policy=FIFO, maxsize=64)
            # LATEST per tile: a tile's new mesh replaces its previous version.
            node.subscribe(keys.map_mesh(f), MeshTile, self.on_message, policy=LATEST)
            # LATEST per drone: the panel draws the current pose; the trajectory samples what arrives.
            node.subscribe(keys.telemetry(f), Telemetry, self.on_message, policy=LATEST)
            if self.cfg.scans or self.ros is not None:  # the LiDAR mount (/tf_static) comes with the scans
                # LATEST per drone: only the newest scan is drawn; an older one waiting is superseded.
                node.subscribe(keys.scan(f), Scan, self.on_message, policy=LATEST)
            # LATEST per drone: each correction replaces the last.
            node.subscribe(keys.trajectory(f), Trajectory, self.on_message, policy=LATEST)
            # LATEST: a plot needs the current figures; the trainer sends ~1 Hz.
            node.subscribe(keys.trainer_metrics(f), TrainerMetrics, self.on_message, policy=LATEST)
        # LATEST per service instance: the log says when one appears, rejects or fails.
        node.subscribe(keys.ALL_HEALTH, Health, self.on_message, policy=LATEST)
        node.every(1.0 / self.cfg.flush_hz, self.flush, name="tiles")
        node.every(1.0, self.figures, name="figures")
        if self.cfg.query_cloud:
            threading.Thread(target=self.fetch_state, name="cloud", daemon=True).start()
            node.on_reconnect(lambda: threading.Thread(target=self.fetch_state, name="cloud", daemon=True).start())

    def on_points(self, msg: MapPoints, key: str, live: bool = True) -> None:
        fleet = keys.parse_fleet_key(key)[0]
        with self.lock:
            skip = self._held if time.monotonic() < self.overlap_until else None
            if skip is None and self._seen:
                self._seen.clear()
            self.twin.cloud.add(fleet, msg, skip=skip)
            if self.ros is not None:
                self.ros.on_points(fleet, msg.points, msg.t, live=live)

    def on_message(self, msg, key: str) -> None:
        with self.lock:
            outs = self.twin.on_message(key, msg)
            for o in outs:
                if o.schema in LATCHED:
                    self.latched.setdefault(o.topic, {})[key] = o
            if self.ros is not None and isinstance(msg, (Telemetry, Scan)):
                fleet, drone, _ = keys.parse_drone_key(key)
                if isinstance(msg, Telemetry):
                    self.ros.on_pose(fleet, drone, float(msg.times[-1]), msg.position[-1], msg.attitude[-1])
                else:
                    self.ros.on_mount(fleet, drone, msg.t, msg.mount_offset, msg.mount_rpy)
        if isinstance(msg, Scan) and not self.cfg.scans:
            outs = [o for o in outs if o.schema != fx.POINT_CLOUD]  # subscribed for the mount only
        self.publish(outs)

    def fetch_state(self) -> None:
        """The map and meshes made before this bridge started (or while its link was down); points it already
        holds are left out until OVERLAP_S after the answer was filed, so each map point is served once."""
        import zenoh

        self.overlap_until = time.monotonic() + 3600.0

        def ask(selector: str, msg_type, handler) -> None:
            try:
                replies = list(self.node.session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                                                     timeout=10.0))
            except Exception as e:  # zenoh's own error type: no answer is "nothing yet", the live stream goes on
                log.warning("query %s failed: %s", selector, e)
                return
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
                    self.node.reject(key, "query reply", str(e))
            log.info("%s: %d replies", selector, n)

        for f in self.fleets:
            ask(keys.map_cloud(f), MapPoints, lambda m, k: self.on_points(m, k, live=False))
        self.overlap_until = time.monotonic() + OVERLAP_S
        for f in self.fleets:
            ask(keys.map_mesh(f, "*"), MeshTile, self.on_message)

    def _held(self, key: tuple[str, str], pts: np.ndarray) -> np.ndarray:
        """Which rows of ``pts`` the tile already holds, exactly (the overlap of a map/cloud answer with live
        points: the same float32 coordinates)."""
        seen = self._seen.get(key)
        if seen is None:
            held, _ = self.twin.cloud.tiles[key].arrays()
            seen = self._seen[key] = set(np.ascontiguousarray(held).view("V12").ravel().tolist())
        rows = np.ascontiguousarray(pts).view("V12").ravel().tolist()
        mask = np.fromiter((r in seen for r in rows), bool, count=len(rows))
        seen.update(rows)  # what is not skipped now is filed: held from here on
        return mask

    # -- Foxglove
    def channel(self, topic: str, schema_name: str):
        ch = self.channels.get(topic)
        if ch is None:
            enc, msg_enc, data = fx.schema(schema_name)
            ch = self.channels[topic] = self._fg.Channel(
                topic, schema=self._fg.Schema(name=schema_name, encoding=enc, data=data), message_encoding=msg_enc,
                context=self.context)
        return ch

    def publish(self, outs: list[fx.Out]) -> None:
        if not self.cfg.websocket:  # ROS 2 only (before the server is up, channels are made: it advertises them)
            return
        now = time.time_ns()
        for o in outs:
            self.channel(o.topic, o.schema).log(o.data, log_time=now)
            self.sent += 1

    def resend(self, topic: str) -> None:
        """A client subscribed to ``topic`` (on the SDK's thread, after the subscription is in place): a map tile
        goes out whole at once, a latched topic's newest messages again (each mesh tile's, the trajectory), so a
        late joiner has the state without waiting for the next flush."""
        with self.lock:
            key = self._tile_topics.get(topic)
            if key is not None:
                out = self.twin.tile_message(*key)
                outs = [out] if out is not None else []
            else:
                outs = list(self.latched.get(topic, {}).values())
        self.publish(outs)

    def flush(self) -> None:
        with self.lock:
            outs = self.twin.tile_messages()
            tiles = sorted(self.twin.cloud.tiles)
            if tiles and len(outs) < len(tiles):  # one more in turn: heals a tile message a slow client lost
                self._rr = (self._rr + 1) % len(tiles)
                extra = self.twin.tile_message(*tiles[self._rr])
                if extra is not None and all(o.topic != extra.topic for o in outs):
                    outs.append(extra)
            for fleet, tile in tiles:
                self._tile_topics.setdefault(fx.topic_tile(fleet, tile), (fleet, tile))
            maps = self.ros.due_maps(time.monotonic()) if self.ros is not None else []
        self.publish(outs)
        if maps:
            self.ros.send_maps(maps)

    def figures(self) -> None:
        with self.lock:
            silent = self.twin.silent(time.time())
        self.publish(silent)
        with self.lock:
            self.node.values.update(points=self.twin.cloud.points, tiles=len(self.twin.cloud.tiles),
                                    channels=len(self.channels), sent=self.sent,
                                    ros_published=self.ros.node.published if self.ros is not None else 0)

    def close(self) -> None:
        if self.ros is not None:
            self.ros.node.close()
        try:
            if self.server is not None:
                self.server.stop()
        except Exception:  # already stopped
            log.debug("server stop failed", exc_info=True)


def main(argv: list[str] | None = None) -> int:
    cfg = FoxgloveConfig.from_args(argv)  # --help exits here, before zenoh or the SDK start
    import importlib.util
    import sys

    from aerotwin.common.runtime import Node, setup_logging

    if cfg.ros2 and cfg.certs:
        print("aerotwin foxglove: error: --ros2 on a secure bus: the router's access control has no rule for ROS "
              "keys (rmw_zenoh nodes would need identities of their own); run --ros2 on a plain bus", file=sys.stderr)
        return 2
    if cfg.mesh_as != "triangles" and importlib.util.find_spec("pygltflib") is None:
        print("aerotwin foxglove: error: --mesh-as model needs pygltflib (pip install 'aerotwin[viewer]')",
              file=sys.stderr)
        return 2
    if not cfg.websocket and not cfg.ros2:
        print("aerotwin foxglove: error: --no-websocket without --ros2 serves nothing", file=sys.stderr)
        return 2

    setup_logging(cfg.log_level)
    with Node(FoxgloveConfig.SERVICE, cfg) as node:
        try:
            bridge = FoxgloveBridge(node, cfg)
        except RuntimeError as e:  # the SDK's error for a port it cannot bind
            log.error("aerotwin foxglove: cannot serve on %s:%d: %s", cfg.host, cfg.port, e)
            return 2
        except keys.KeyError_ as e:  # a --fleet that is no key chunk
            log.error("aerotwin foxglove: --fleet: %s", e)
            return 2
        node.on_close(bridge.close)
        node.spin()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
