"""The twin as a ROS 2 bag: rosbag2, MCAP storage, CDR, written with ``rosbags`` (no ROS installation needed).

    bag = Rosbag2Twin("out_bag")          # a directory: metadata.yaml + out_bag_0.mcap
    bag.map_cloud(t, "city", points, drone_idx)
    bag.transform(t, "map", "drone/d0", xyz, rpy)
    bag.path(t, "city", "d0", positions, attitudes)
    bag.close()

| topic                      | type                      | frame                    |
|----------------------------|---------------------------|--------------------------|
| /{fleet}/map               | sensor_msgs/PointCloud2   | map (the whole map)      |
| /{fleet}/map/points        | sensor_msgs/PointCloud2   | map (each increment)     |
| /{fleet}/drone/{d}/scan    | sensor_msgs/PointCloud2   | drone/{d}/lidar          |
| /tf, /tf_static            | tf2_msgs/TFMessage        | map → drone/{d} → lidar  |
| /{fleet}/drone/{d}/path    | nav_msgs/Path             | map                      |

A point is x, y, z (FLOAT32) and ``drone`` (UINT16, the drone's index by first appearance), little-endian,
``height`` 1 (unordered). Frames are the one TF tree of ``bus_schema/README.md`` (:mod:`.frames`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import frames

DISTRO = "ROS2_HUMBLE"
"""The type store the messages are defined from: Humble's sensor_msgs, tf2_msgs and nav_msgs (the same
definitions in every ROS 2 release since)."""


class RosMessages:
    """The twin's ROS 2 messages as ``rosbags`` objects (Humble's definitions), for a bag (:class:`Rosbag2Twin`) and
    the live rmw_zenoh publisher (``aerotwin.viewer.ros2``) alike; ``serialize`` gives the CDR bytes (the 4-byte
    encapsulation header first, little-endian) that both a bag and rmw_zenoh carry."""

    POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
    TF_MESSAGE = "tf2_msgs/msg/TFMessage"
    PATH = "nav_msgs/msg/Path"

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(getattr(Stores, DISTRO))
        self.T = self.ts.types

    def serialize(self, msg, msgtype: str) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msgtype))

    def type_hash(self, msgtype: str) -> str:
        """The type's RIHS01 hash (REP 2011: sha256 of its type description), as rmw_zenoh's keys carry it."""
        return self.ts.hash_rihs01(msgtype)

    def header(self, t: float, frame_id: str):
        sec, nsec = frames.stamp(t)
        return self.T["std_msgs/msg/Header"](stamp=self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                             frame_id=frame_id)

    def pose(self, xyz, rpy):
        T = self.T
        q = frames.quaternion_zyx(rpy)
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def point_cloud2(self, t: float, frame_id: str, points: np.ndarray, drone: np.ndarray | None = None):
        """A sensor_msgs/PointCloud2 of (N, 3) points: x, y, z float32, and a uint16 ``drone`` field where given."""
        T = self.T
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        names = ["x", "y", "z"] + ([] if drone is None else ["drone"])
        rec = np.empty(len(pts), np.dtype({"names": names, "formats": ["<f4"] * 3 + ["<u2"] * (drone is not None)}))
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if drone is not None:
            rec["drone"] = drone
        PF = T["sensor_msgs/msg/PointField"]
        fields = [PF(name=n, offset=rec.dtype.fields[n][1], datatype=PF.FLOAT32 if n != "drone" else PF.UINT16,
                     count=1) for n in rec.dtype.names]
        return T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t, frame_id), height=1, width=len(pts), fields=fields, is_bigendian=False,
            point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * len(pts),
            data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)

    def transform_stamped(self, t: float, parent: str, child: str, xyz, rpy):
        T = self.T
        q = frames.quaternion_zyx(rpy)
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3]))))

    def tf_message(self, transforms: list):
        return self.T["tf2_msgs/msg/TFMessage"](transforms=list(transforms))

    def path(self, t: float, positions: np.ndarray, attitudes: np.ndarray, times: np.ndarray | None = None,
             frame_id: str = frames.MAP):
        """A nav_msgs/Path in ``frame_id`` (each pose stamped with its own time where ``times`` is given)."""
        T = self.T
        pos = np.asarray(positions, np.float64).reshape(-1, 3)
        att = np.asarray(attitudes, np.float64).reshape(-1, 3)
        ts = np.full(len(pos), float(t)) if times is None else np.asarray(times, np.float64)
        poses = [T["geometry_msgs/msg/PoseStamped"](header=self.header(tt, frame_id), pose=self.pose(p, a))
                 for tt, p, a in zip(ts, pos, att)]
        return T["nav_msgs/msg/Path"](header=self.header(t, frame_id), poses=poses)


class Rosbag2Twin:
    """A rosbag2 being written; every method takes the message time ``t`` in seconds (bus time)."""

    def __init__(self, path: str | Path):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.msgs = RosMessages()
        self.ts, self.T = self.msgs.ts, self.msgs.T
        self._w = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
        self._w.open()
        self._conns: dict[str, object] = {}
        self.count = 0
        self._static: dict[tuple[str, str], object] = {}  # every static transform so far, as tf2's broadcaster keeps

    # -- plumbing
    def _write(self, topic: str, msgtype: str, msg, t: float, latched: bool = False) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            qos = [_latched_qos()] if latched else []
            conn = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts,
                                                               offered_qos_profiles=qos)
        self._w.write(conn, int(round(float(t) * 1e9)), self.ts.serialize_cdr(msg, msgtype))
        self.count += 1

    def point_cloud2(self, t: float, frame_id: str, points: np.ndarray, drone: np.ndarray | None = None):
        return self.msgs.point_cloud2(t, frame_id, points, drone)

    # -- what the twin writes
    def map_cloud(self, t: float, fleet: str, points: np.ndarray, drone: np.ndarray | None = None,
                  increment: bool = False) -> None:
        """The map (``increment`` False: all of it, on /{fleet}/map) or one map/points increment."""
        topic = f"/{fleet}/map" + ("/points" if increment else "")
        self._write(topic, RosMessages.POINT_CLOUD2, self.point_cloud2(t, frames.MAP, points, drone), t,
                    latched=not increment)

    def scan(self, t: float, fleet: str, drone: str, points: np.ndarray) -> None:
        self._write(f"/{fleet}/drone/{drone}/scan", RosMessages.POINT_CLOUD2,
                    self.point_cloud2(t, frames.lidar_frame(drone), points), t)

    def transform(self, t: float, parent: str, child: str, xyz, rpy, static: bool = False) -> None:
        """One geometry_msgs/TransformStamped on /tf; or, ``static``, a parent/child pair's first on /tf_static,
        which (as tf2_ros' StaticTransformBroadcaster does) carries every static transform so far (latched)."""
        if static and (parent, child) in self._static:
            return
        tf = self.msgs.transform_stamped(t, parent, child, xyz, rpy)
        if static:
            self._static[(parent, child)] = tf
        self._write("/tf_static" if static else "/tf", RosMessages.TF_MESSAGE,
                    self.msgs.tf_message(list(self._static.values()) if static else [tf]), t, latched=static)

    def path(self, t: float, fleet: str, drone: str, positions: np.ndarray, attitudes: np.ndarray,
             times: np.ndarray | None = None) -> None:
        """A nav_msgs/Path in ``map`` (each pose stamped with its own time where ``times`` is given)."""
        self._write(f"/{fleet}/drone/{drone}/path", RosMessages.PATH,
                    self.msgs.path(t, positions, attitudes, times), t)

    def close(self) -> None:
        self._w.close()

    def __enter__(self) -> "Rosbag2Twin":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _latched_qos():
    """Reliable, transient local, keep last 1: what tf2's static broadcaster and a map server offer, so `ros2 bag
    play` serves /tf_static and the whole map to a node that subscribes after they were played."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(0, 0)  # 0, 0: the default (no deadline, no lifespan, no lease)
    return Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, never, never,
               QosLiveliness.AUTOMATIC, never, False)


def write_map(path: str | Path, fleet: str, t: float, points: np.ndarray, drone: np.ndarray | None = None) -> int:
    """A bag of one message: the fleet's whole map on /{fleet}/map (``aerotwin export --format rosbag2``)."""
    with Rosbag2Twin(path) as bag:
        bag.map_cloud(t, fleet, points, drone)
    return len(points)
