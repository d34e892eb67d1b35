"""The twin as live ROS 2 topics over rmw_zenoh (``aerotwin foxglove --ros2``): a ROS 2 node running
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` on the same zenoh router sees them in ``ros2 topic list`` and subscribes to them
like any ROS publisher's. No ROS installation here: the keys, tokens and attachments follow rmw_zenoh's conventions
(``aerotwin.formats.rmw_zenoh``), the payloads are CDR from ``rosbags`` (``aerotwin.formats.rosbag2.RosMessages``,
the same messages as ``aerotwin export --format rosbag2``).

| ROS topic                    | type                    | QoS                               | frame              |
|------------------------------|-------------------------|-----------------------------------|--------------------|
| /{fleet}/map                 | sensor_msgs/PointCloud2 | reliable, transient local, last 1 | map (whole map)    |
| /{fleet}/map/points          | sensor_msgs/PointCloud2 | reliable, volatile, last 10       | map (increments)   |
| /tf                          | tf2_msgs/TFMessage      | reliable, volatile, last 100      | map → drone/{d}    |
| /tf_static                   | tf2_msgs/TFMessage      | reliable, transient local, last 1 | drone/{d} → lidar  |
| /{fleet}/drone/{d}/path      | nav_msgs/Path           | reliable, volatile, last 10       | map                |

``{fleet}`` and ``{d}`` are the bus names as ROS name tokens (``rmw_zenoh.ros_name``: 'city-1' → 'city_1'). The whole
map goes out at most once per ``period_s`` while it changes; a late subscriber with transient-local durability gets the
newest whole map from the publisher's cache, as from a ROS map server.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from aerotwin.formats import frames
from aerotwin.formats import rmw_zenoh as rz
from aerotwin.formats.rosbag2 import RosMessages

log = logging.getLogger(__name__)


class _Endpoint:
    __slots__ = ("pub", "token", "gid", "seq", "msgtype")

    def __init__(self, pub, token, gid: bytes, msgtype: str):
        self.pub, self.token, self.gid, self.seq, self.msgtype = pub, token, gid, 0, msgtype


class RmwZenohNode:
    """One ROS 2 node on a zenoh session: its liveliness token, and a publisher (advanced publisher + token) per
    topic, declared on first use. Thread-safe."""

    def __init__(self, session, domain: int = 0, name: str = "aerotwin", namespace: str = "/"):
        self.session, self.domain, self.name, self.namespace = session, int(domain), name, namespace
        self.msgs = RosMessages()
        self.zid = str(session.info.zid())
        self.nid = 0
        self._lock = threading.Lock()
        self._endpoints: dict[str, _Endpoint] = {}
        self._next_id = 1
        self.node_token = rz.node_token(self.domain, self.zid, self.nid, namespace, name)
        self._node_live = session.liveliness().declare_token(self.node_token)
        self.published = 0

    def endpoint(self, topic: str, msgtype: str, qos: rz.Qos) -> _Endpoint:
        import zenoh
        import zenoh.ext as zx

        with self._lock:
            ep = self._endpoints.get(topic)
            if ep is not None:
                return ep
            rz.check_topic(topic)
            h = self.msgs.type_hash(msgtype)
            token = rz.endpoint_token(self.domain, self.zid, self.nid, self._next_id, rz.PUBLISHER, self.namespace,
                                      self.name, topic, msgtype, h, qos)
            self._next_id += 1
            kw = {}
            if qos.transient_local:  # as rmw_zenoh: a cache of `depth` samples a late subscription queries
                kw = {"cache": zx.CacheConfig(qos.depth), "publisher_detection": True}
                if qos.reliability == rz.RELIABLE:
                    kw["sample_miss_detection"] = zx.MissDetectionConfig(heartbeat=None,
                                                                         sporadic_heartbeat=rz.HEARTBEAT_S)
            reliable = qos.reliability == rz.RELIABLE
            pub = zx.declare_advanced_publisher(
                self.session, rz.data_key(self.domain, topic, msgtype, h),
                congestion_control=(zenoh.CongestionControl.BLOCK if reliable and qos.history == rz.KEEP_ALL
                                    else zenoh.CongestionControl.DROP),
                reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT, **kw)
            live = self.session.liveliness().declare_token(token)
            ep = self._endpoints[topic] = _Endpoint(pub, live, rz.gid(token), msgtype)
            log.info("ROS 2 publisher %s [%s] on %s", topic, msgtype, rz.data_key(self.domain, topic, msgtype, h))
            return ep

    def publish(self, topic: str, msgtype: str, msg, qos: rz.Qos = rz.DEFAULT_QOS) -> None:
        ep = self.endpoint(topic, msgtype, qos)
        payload = self.msgs.serialize(msg, msgtype)
        with self._lock:
            ep.seq += 1
            att = rz.attachment(ep.seq, time.time_ns(), ep.gid)
        ep.pub.put(payload, attachment=att)
        self.published += 1

    def close(self) -> None:
        with self._lock:
            eps, self._endpoints = list(self._endpoints.values()), {}
        for ep in eps:
            for x in (ep.token, ep.pub):
                try:
                    x.undeclare()
                except Exception:  # the session closed first
                    log.debug("undeclare failed", exc_info=True)
        try:
            self._node_live.undeclare()
        except Exception:  # the session closed first
            log.debug("undeclare failed", exc_info=True)


class Ros2Twin:
    """The bridge's state (a ``FoxgloveTwin``: its tiled map and drones' paths) as ROS 2 topics. The bridge calls
    ``on_points`` / ``on_pose`` / ``on_mount`` as bus messages come and ``tick`` on its timer."""

    def __init__(self, node: RmwZenohNode, twin, period_s: float = 2.0):
        self.node, self.twin, self.period_s = node, twin, float(period_s)
        self.m = node.msgs
        self._dirty: set[str] = set()
        self._last_map: dict[str, float] = {}
        self._last_path: dict[tuple[str, str], float] = {}
        self._static: dict[tuple[str, str], object] = {}

    def topic(self, fleet: str, rest: str) -> str:
        return f"/{rz.ros_name(fleet)}/{rest}"

    def on_points(self, fleet: str, points: np.ndarray, t: float, live: bool) -> None:
        """Points filed into the twin's map: the whole map is due again; a live increment goes out as it is."""
        self._dirty.add(fleet)
        if live and len(points):
            self.node.publish(self.topic(fleet, "map/points"), RosMessages.POINT_CLOUD2,
                              self.m.point_cloud2(t, self.twin.frame(fleet, frames.MAP), points))

    def on_pose(self, fleet: str, drone: str, t: float, xyz, rpy) -> None:
        f = self.twin.frame
        tf = self.m.transform_stamped(t, f(fleet, frames.MAP), f(fleet, frames.drone_frame(drone)), xyz, rpy)
        self.node.publish("/tf", RosMessages.TF_MESSAGE, self.m.tf_message([tf]), rz.TF)
        if t - self._last_path.get((fleet, drone), -np.inf) >= 1.0:  # Foxglove's trajectory period: 1 s
            self._last_path[(fleet, drone)] = t
            pos, att = self.twin.trajectory(fleet, drone)
            if len(pos):
                self.node.publish(self.topic(fleet, f"drone/{rz.ros_name(drone)}/path"), RosMessages.PATH,
                                  self.m.path(t, pos, att, frame_id=f(fleet, frames.MAP)))

    def on_mount(self, fleet: str, drone: str, t: float, xyz, rpy) -> None:
        """A LiDAR mount (each scan carries it): on /tf_static when new or moved, every static transform so far in
        one latched message, as tf2_ros' StaticTransformBroadcaster sends."""
        f = self.twin.frame
        pair = (f(fleet, frames.drone_frame(drone)), f(fleet, frames.lidar_frame(drone)))
        old = self._static.get(pair)
        new = (tuple(np.round(np.asarray(xyz, float), 6)), tuple(np.round(np.asarray(rpy, float), 6)))
        if old is not None and old[0] == new:
            return
        self._static[pair] = (new, self.m.transform_stamped(t, *pair, xyz, rpy))
        self.node.publish("/tf_static", RosMessages.TF_MESSAGE,
                          self.m.tf_message([tf for _, tf in self._static.values()]), rz.LATCHED)

    def whole_map(self, fleet: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(points, drone index, newest time) of every tile of ``fleet`` (the caller holds the twin's lock)."""
        ps, ds, t = [], [], 0.0
        for (fl, _tile), tile in sorted(self.twin.cloud.tiles.items()):
            if fl == fleet and tile.n:
                p, d = tile.arrays()
                ps.append(p)
                ds.append(d)
                t = max(t, tile.t)
        if not ps:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.uint16), t
        return np.concatenate(ps), np.concatenate(ds), t

    def due_maps(self, now: float) -> list[tuple[str, object]]:
        """The whole-map messages due now (under the twin's lock: built from its tiles); publish them with
        :meth:`send_maps` outside it."""
        out = []
        for fleet in sorted(self._dirty):
            if now - self._last_map.get(fleet, -np.inf) < self.period_s:
                continue
            self._dirty.discard(fleet)
            self._last_map[fleet] = now
            pts, dr, t = self.whole_map(fleet)
            out.append((fleet, self.m.point_cloud2(t, self.twin.frame(fleet, frames.MAP), pts, dr)))
        return out

    def send_maps(self, maps: list[tuple[str, object]]) -> None:
        for fleet, msg in maps:
            self.node.publish(self.topic(fleet, "map"), RosMessages.POINT_CLOUD2, msg, rz.LATCHED)
