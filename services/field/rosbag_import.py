"""ROS recordings → our telemetry + scan stream (an MCAP the processor replays).

    aerotwin import rosbag IN OUT.mcap --points TOPIC [--imu TOPIC] [--gnss TOPIC] [--odom TOPIC]
    aerotwin import rosbag IN --list

IN is a ROS 1 bag (``.bag``), a rosbag2 folder (sqlite3 or MCAP storage; or one of its ``.db3`` files) or an
MCAP file in ROS 1 or ROS 2 encoding (what ``rosbag2``, Foxglove and ``mcap convert`` write). The rosbags
library reads bags and rosbag2 folders; a bare MCAP is read with the ``mcap`` library (rosbags refuses the
``ros1`` profile) and its messages are deserialised by the same rosbags typestore.

Message definitions: those the recording embeds first; then the standard messages of ROS 1 Noetic (for
ROS 1 encoding) or ROS 2 Humble (CDR: the last distribution whose rosbag2 did not embed definitions), and the
drivers' own packet messages, registered here from their documented ``.msg`` text (``velodyne_msgs``,
``ouster_ros``). A topic whose type is still unknown, or whose definition does not parse, is listed with the
reason and skipped when asked for; the rest imports.

What is read:

- ``--points``: ``sensor_msgs/PointCloud2`` of any layout (aerotwin.field.pointcloud2), or the raw packets the
  drivers record — ``velodyne_msgs/VelodyneScan`` (decoded by aerotwin.field.velodyne, ``--calibration``)
  and ``ouster_ros/PacketMsg`` lidar packets (aerotwin.field.ouster; needs the sensor's ``--metadata``
  JSON) — cut into rotations by the SweepAssembler. Each cloud / rotation is one Scan stamped at its last
  point, deskewed to that time with the per-point times and the body poses between (sweeps.deskew).
- ``--gnss`` ``sensor_msgs/NavSatFix``: the positions (local ENU around the first fix, or ``--geo-zero``),
  the fix quality from its status; ``--odom`` ``nav_msgs/Odometry``: positions when there is no GNSS (the
  odom frame taken as local ENU at the zero, REP-105) and the attitude; ``--imu`` ``sensor_msgs/Imu``: the
  attitude where there is no odometry — its orientation when the driver fills it, otherwise its gyro and
  accelerometer through a complementary filter. Nothing: the body stands still at the zero.
- ``/tf_static`` (and ``/tf``, first transform per frame pair): the LiDAR's mount in the body frame (the
  odometry's child frame, else the IMU's frame, else the root of the LiDAR's tree; ``--body-frame``).

Clocks: every message is placed at its header stamp. Where the topics' stamps disagree with one another by
more than ``CLOCK_TOLERANCE_S`` (a sensor stamping in its own clock, as the Ouster IMU does) each topic is
moved onto the recorder's clock by its median (log time − stamp) — the per-point times keep their spacing.

Bad input never stops the import: a missing topic, an unknown type, a message that does not deserialise,
a cloud of an unreadable layout is one line naming the file and topic (and counted); the rest is imported.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from aerotwin.core.frames import rotation_zyx, rpy_from_rotation

from .geodesy import geodetic_to_enu, quaternion_to_rotation
from .importers import Track, finite_difference_velocity, strictly_increasing, write_track
from .pointcloud2 import CloudLayoutError, decode_pointcloud2, stamp_seconds

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
OUSTER_PACKETS = ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg")

# The drivers' packet messages as their packages document them (velodyne_msgs/msg/*.msg, ouster_ros/msg/
# PacketMsg.msg); recordings of the drivers often carry no definitions (rosbag2 before Iron embeds none).
DRIVER_MESSAGES = {
    "velodyne_msgs/msg/VelodynePacket": "# Raw Velodyne LIDAR packet.\n"
                                        "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": "# Velodyne LIDAR scan packets.\n"
                                      "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
    "ouster_ros/msg/PacketMsg": "uint8[] buf\n",
    "ouster_sensor_msgs/msg/PacketMsg": "uint8[] buf\n",
}

CLOCK_TOLERANCE_S = 1.0  # topics whose stamps agree within this share the header clock
EXTRAPOLATE_S = 0.5  # a scan this far outside the telemetry's span still gets the nearest pose; further: dropped
OUSTER_BATCH = 64  # lidar packets decoded at once (one 1024-column frame is 64 packets of 16 columns)
AHRS_GAIN = 0.5  # rad/s per rad of tilt error: the complementary filter's pull towards the accelerometer's gravity
NAVSAT_FIX_QUALITY = {-1: 0, 0: 1, 1: 2, 2: 4}  # NavSatStatus NO_FIX, FIX, SBAS_FIX, GBAS_FIX → NMEA GGA quality


def ros2_name(msgtype: str) -> str:
    """``pkg/Name`` (ROS 1, MCAP schema names) → ``pkg/msg/Name`` (rosbags' names)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


# ---------------------------------------------------------------- reading any ROS recording

@dataclass
class Topic:
    name: str
    msgtype: str  # rosbags' name: pkg/msg/Name
    count: int
    encoding: str  # "ros1" or "cdr"
    problem: str = ""  # why its messages cannot be read ("" = readable)


@dataclass
class Recording:
    """An opened ROS recording: its topics, and its messages deserialised (bad ones counted, not raised)."""

    path: Path
    kind: str
    topics: dict[str, Topic]
    _iter: object  # (topic names) -> iterator of (topic, log_ns, raw bytes)
    _stores: dict
    errors: Counter = field(default_factory=Counter)
    _close: object = None  # releases the reader (a rosbags reader holds its files open)
    notes: list[str] = field(default_factory=list)  # what is wrong with the file itself (cut short)

    def close(self) -> None:
        if self._close is not None:
            self._close()
            self._close = None

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def messages(self, names) -> Iterator[tuple[str, int, object]]:
        """(topic, log time ns, message) of the readable topics among ``names``, in log-time order."""
        wanted = [n for n in names if n in self.topics and not self.topics[n].problem]
        if not wanted:
            return
        for topic, ns, raw in self._iter(wanted):
            tp = self.topics[topic]
            store = self._stores[tp.encoding]
            try:
                msg = store.deserialize_ros1(raw, tp.msgtype) if tp.encoding == "ros1" else \
                    store.deserialize_cdr(raw, tp.msgtype)
            except Exception as e:  # a truncated or mistyped message: that message only
                if not self.errors[topic]:
                    log.warning("%s: %s: a %s message does not deserialise (%s); skipped", self.path, topic,
                                tp.msgtype, e)
                self.errors[topic] += 1
                continue
            yield topic, ns, msg


def _typestores(defs: dict[str, tuple[str, str, str, str]], topics: dict[str, Topic]) -> dict:
    """One rosbags typestore per encoding: the base distribution's messages, the drivers' messages, then what the
    recording embeds (``defs``: topic → (encoding, msgtype, format 'msg'/'idl'/'', text)). A topic whose own
    definition does not parse, or whose type the store cannot resolve, gets its ``problem`` set."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_idl, get_types_from_msg

    stores = {}
    for enc in {t.encoding for t in topics.values()}:
        typs = dict(get_typestore(Stores.ROS1_NOETIC if enc == "ros1" else Stores.ROS2_HUMBLE).fielddefs)
        for name, text in DRIVER_MESSAGES.items():
            typs.update(get_types_from_msg(text, name))
        for topic, (e, msgtype, fmt, text) in defs.items():
            if e != enc or not fmt:
                continue
            try:
                typs.update(get_types_from_msg(text, msgtype) if fmt == "msg" else get_types_from_idl(text))
            except Exception as err:
                topics[topic].problem = f"its embedded {msgtype} definition does not parse ({err})"
        store = get_typestore(Stores.EMPTY)
        store.register(typs)
        stores[enc] = store
    for tp in topics.values():
        if tp.problem:
            continue
        if tp.encoding not in ("ros1", "cdr"):
            tp.problem = f"message encoding {tp.encoding!r} is not ROS (ros1/cdr)"
            continue
        try:
            stores[tp.encoding].get_msgdef(tp.msgtype)
        except Exception:
            tp.problem = (f"no definition of {tp.msgtype}: the recording embeds none and it is not a standard or "
                          "driver message")
    return stores


def open_recording(path: str | Path) -> Recording:
    """A ROS 1 bag, a rosbag2 folder / .db3, or a ROS MCAP. Raises ``ValueError`` naming the file when it
    cannot be opened at all."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    try:
        if path.is_file() and path.suffix == ".mcap":
            return _open_mcap(path)
        return _open_rosbags(path)
    except ValueError:
        raise
    except Exception as e:
        raise ValueError(f"{path}: cannot be read as a ROS recording ({type(e).__name__}: {e})") from e


def _mcap_stream(path: Path, notes: list[str] | None = None) -> Iterator[tuple[object, object, object]]:
    """(schema, channel, message) records in file order, without the summary: a recording cut short (no footer,
    a truncated record) is read up to where it ends; that end is one line in ``notes``."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, chans, n = {}, {}, 0
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    chans[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in chans:
                    n += 1
                    ch = chans[rec.channel_id]
                    yield schemas.get(ch.schema_id), ch, rec
        except Exception as e:  # the truncation: what came before it is kept
            if notes is not None:
                notes.append(f"{path}: the file ends early ({type(e).__name__}: {e}); {n} messages before it are read")


def _open_mcap(path: Path) -> Recording:
    from mcap.reader import make_reader

    notes: list[str] = []
    summary = None
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer / summary: a recording cut short
            summary = None
    indexed = summary is not None and summary.statistics is not None
    if indexed:
        chans, schemas = summary.channels, summary.schemas
        counts = Counter(summary.statistics.channel_message_counts)
    else:  # one pass over the records
        chans, counts, schemas = {}, Counter(), {}
        for schema, channel, _msg in _mcap_stream(path, notes):
            chans[channel.id] = channel
            counts[channel.id] += 1
            if schema is not None:
                schemas[schema.id] = schema
        for line in notes:
            log.warning("%s", line)
    topics: dict[str, Topic] = {}
    defs = {}
    for cid, ch in chans.items():
        sc = schemas.get(ch.schema_id)
        name = ros2_name(sc.name) if sc is not None else ""
        if ch.topic in topics:  # the same topic from two publishers: one topic
            topics[ch.topic].count += counts.get(cid, 0)
            continue
        enc = ch.message_encoding
        topics[ch.topic] = Topic(ch.topic, name, counts.get(cid, 0), enc)
        if sc is None:
            topics[ch.topic].problem = "its channel has no schema"
            continue
        fmt = {"ros1msg": "msg", "ros2msg": "msg", "ros2idl": "idl", "omgidl": "idl"}.get(sc.encoding, "")
        text = sc.data.decode("utf-8", "replace")
        if fmt and text.strip():
            defs[ch.topic] = (enc, name, fmt, text)
    stores = _typestores(defs, topics)
    ros1 = any(t.encoding == "ros1" for t in topics.values())

    def iterate(names):
        if not indexed:
            wanted = set(names)
            for _s, ch, msg in _mcap_stream(path):
                if ch.topic in wanted:
                    yield ch.topic, msg.log_time, msg.data
            return
        with open(path, "rb") as f:
            for _s, ch, msg in make_reader(f).iter_messages(topics=list(names), log_time_order=True):
                yield ch.topic, msg.log_time, msg.data

    return Recording(path, "MCAP (ROS 1 encoding)" if ros1 else "MCAP (ROS 2 encoding)", topics, iterate, stores,
                     notes=notes)


def _open_rosbags(path: Path) -> Recording:
    if path.is_file() and path.suffix == ".bag":
        from rosbags.rosbag1 import Reader

        kind, enc = "ROS 1 bag", "ros1"
    else:
        from rosbags.rosbag2 import Reader

        kind, enc = "rosbag2", "cdr"
    reader = Reader(path)
    reader.open()
    try:
        return _rosbags_recording(path, reader, kind, enc)
    except BaseException:
        reader.close()
        raise


def _rosbags_recording(path: Path, reader, kind: str, enc: str) -> Recording:
    from rosbags.interfaces import MessageDefinitionFormat

    if kind == "rosbag2":
        files = [path] if path.is_file() else list(path.iterdir())
        storage = "MCAP" if any(f.suffix == ".mcap" for f in files) else "sqlite3"
        kind = f"rosbag2 ({storage} storage)"
    topics: dict[str, Topic] = {}
    defs = {}
    conns_of: dict[str, list] = defaultdict(list)
    for c in reader.connections:
        conns_of[c.topic].append(c)
        if c.topic in topics:
            topics[c.topic].count += c.msgcount
            continue
        e = getattr(c.ext, "serialization_format", enc) if kind != "ROS 1 bag" else "ros1"
        topics[c.topic] = Topic(c.topic, ros2_name(c.msgtype), c.msgcount, e)
        fmt = {MessageDefinitionFormat.MSG: "msg", MessageDefinitionFormat.IDL: "idl"}.get(c.msgdef.format, "")
        if fmt and c.msgdef.data.strip():
            defs[c.topic] = (e, ros2_name(c.msgtype), fmt, c.msgdef.data)
    stores = _typestores(defs, topics)

    def iterate(names):
        conns = [c for n in names for c in conns_of[n]]
        for c, ns, raw in reader.messages(connections=conns):
            yield c.topic, ns, raw

    return Recording(path, kind, topics, iterate, stores, _close=reader.close)


def list_recording(path: str | Path) -> list[str]:
    """The lines ``--list`` prints: the recording's kind and span, then topic, type, count (and why a topic
    cannot be read)."""
    with open_recording(path) as rec:
        return _listing(path, rec)


def _listing(path, rec: Recording) -> list[str]:
    lines = [f"{path}: {rec.kind}, {len(rec.topics)} topics, {sum(t.count for t in rec.topics.values())} messages"]
    lines += [f"  problem: {n}" for n in rec.notes]
    width = max((len(n) for n in rec.topics), default=0)
    twidth = max((len(t.msgtype or "?") for t in rec.topics.values()), default=0)
    for name in sorted(rec.topics):
        tp = rec.topics[name]
        line = f"  {name:<{width}}  {tp.msgtype or '?':<{twidth}}  {tp.count:>6}"
        if tp.problem:
            line += f"  (unreadable: {tp.problem})"
        lines.append(line)
    return lines


# ---------------------------------------------------------------- frames (/tf_static)

class FrameTree:
    """Static transforms: ``x_parent = R · x_child + p`` per child frame (tf's TransformStamped)."""

    def __init__(self):
        self.parent: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}

    def add_tf_message(self, msg) -> None:
        for tr in msg.transforms:
            child, parent = tr.child_frame_id.lstrip("/"), tr.header.frame_id.lstrip("/")
            if child in self.parent or child == parent:
                continue  # the first transform of each frame: the mount does not move
            q = tr.transform.rotation
            R = quaternion_to_rotation([q.w, q.x, q.y, q.z])
            v = tr.transform.translation
            self.parent[child] = (parent, R, np.array([v.x, v.y, v.z], float))

    def to_root(self, frame: str) -> tuple[str, np.ndarray, np.ndarray]:
        """(root frame, R, p) with x_root = R · x_frame + p."""
        R, p, seen = np.eye(3), np.zeros(3), set()
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            parent, Rc, pc = self.parent[frame]
            R, p = Rc @ R, Rc @ p + pc
            frame = parent
        return frame, R, p

    def transform(self, target: str, source: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(R, p) with x_target = R · x_source + p, or None when the two frames are not connected."""
        rt, Rt, pt = self.to_root(target.lstrip("/"))
        rs, Rs, ps = self.to_root(source.lstrip("/"))
        if rt != rs:
            return None
        return Rt.T @ Rs, Rt.T @ (ps - pt)

    def root(self, frame: str) -> str:
        return self.to_root(frame.lstrip("/"))[0]


# ---------------------------------------------------------------- telemetry from Imu / NavSatFix / Odometry

def complementary_attitude(t, gyro, accel, gain: float = AHRS_GAIN) -> np.ndarray:
    """(K, 3) roll, pitch, yaw of the IMU frame from its rates (rad/s, IMU frame) and specific force (m/s², IMU
    frame): the gyro integrated on SO(3), roll and pitch pulled towards the accelerometer's gravity direction
    at ``gain`` rad/s per rad (Mahony's filter without the bias term); yaw starts at 0 (nothing observes it)."""
    a0 = np.mean(accel[: max(1, min(len(accel), 20))], axis=0)
    roll0, pitch0 = math.atan2(a0[1], a0[2]), math.atan2(-a0[0], math.hypot(a0[1], a0[2]))
    R = rotation_zyx([roll0, pitch0, 0.0])
    out = np.empty((len(t), 3))
    out[0] = (roll0, pitch0, 0.0)
    for k in range(1, len(t)):
        dt = float(t[k] - t[k - 1])
        w = np.asarray(gyro[k - 1], float).copy()
        a = np.asarray(accel[k - 1], float)
        na = np.linalg.norm(a)
        if 0.5 * 9.81 < na < 1.5 * 9.81:  # only near 1 g is the accelerometer a gravity sensor
            w += gain * np.cross(a / na, R[2])  # R[2] = world up in the IMU frame
        ang = np.linalg.norm(w) * dt
        if ang > 0:
            kx, ky, kz = w / np.linalg.norm(w)
            K = np.array([[0, -kz, ky], [kz, 0, -kx], [-ky, kx, 0]])
            R = R @ (np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K)
        out[k] = rpy_from_rotation(R)
    out[:, 2] = np.unwrap(out[:, 2])
    return out


@dataclass
class PoseSeries:
    """Samples of one source on the recording's common clock, in its own frame."""

    t: np.ndarray
    values: np.ndarray
    frame: str = ""


def _series(rows, frame="") -> PoseSeries | None:
    if not rows:
        return None
    a = np.asarray(rows, float)
    idx = strictly_increasing(a[:, 0])
    return PoseSeries(a[idx, 0], a[idx, 1:], frame)


# ---------------------------------------------------------------- the import

@dataclass
class ImportReport:
    scans: int = 0
    points: int = 0
    no_returns: int = 0
    telemetry_samples: int = 0
    problems: list[str] = field(default_factory=list)  # one line each: file, topic, what was wrong
    counters: Counter = field(default_factory=Counter)
    mount: str = ""
    clock: str = "header stamps"

    def problem(self, line: str) -> None:
        log.warning("%s", line)
        self.problems.append(line)


def _msg_stamp(msg) -> float | None:
    h = getattr(msg, "header", None)
    if h is None:
        return None
    s = stamp_seconds(h.stamp)
    return s if s > 0 else None


def read_rosbag(path: str | Path, points: str, imu: str | None = None, gnss: str | None = None,
                odom: str | None = None, geo_zero=None, calibration=None, metadata=None,
                body_frame: str | None = None, deskew_scans: bool = True) -> tuple[Track, ImportReport]:
    """The recording as a :class:`~aerotwin.field.importers.Track` (telemetry + deskewed scans) and a report of
    what was read and what was wrong. Raises ``ValueError`` only when the file cannot be opened or yields no
    scan at all."""
    with open_recording(path) as rec:
        return _read(rec, path, points, imu, gnss, odom, geo_zero, calibration, metadata, body_frame, deskew_scans)


def _read(rec: Recording, path, points, imu, gnss, odom, geo_zero, calibration, metadata, body_frame,
          deskew_scans) -> tuple[Track, ImportReport]:
    from .sweeps import deskew

    rep = ImportReport()
    rep.problems += rec.notes
    scans: list[tuple[float, np.ndarray]] = []
    roles = {"points": points, "imu": imu, "gnss": gnss, "odom": odom}
    expected = {"points": (POINTCLOUD2, VELODYNE_SCAN, *OUSTER_PACKETS), "imu": (IMU, *OUSTER_PACKETS),
                "gnss": (NAVSATFIX,),
                "odom": (ODOMETRY,)}
    use: dict[str, str] = {}
    for role, topic in roles.items():
        if not topic:
            continue
        tp = rec.topics.get(topic)
        if tp is None:
            rep.problem(f"{path}: --{role} {topic}: no such topic (topics: {', '.join(sorted(rec.topics))})")
        elif tp.problem:
            rep.problem(f"{path}: --{role} {topic}: {tp.problem}")
        elif tp.msgtype not in expected[role]:
            rep.problem(f"{path}: --{role} {topic}: is {tp.msgtype}, expected {' or '.join(expected[role])}")
        else:
            use[role] = topic
    if "points" not in use:
        raise ValueError(f"{path}: nothing to import: the --points topic {points!r} cannot be read")
    tf_topics = [n for n, tp in rec.topics.items() if tp.msgtype == TF and not tp.problem]
    if metadata is None and any(rec.topics[use[r]].msgtype in OUSTER_PACKETS for r in use):
        metadata = metadata_from_topic(rec)
    ouster = None  # one decoder for the lidar and IMU packets: one sensor clock
    if metadata is not None and any(rec.topics[use[r]].msgtype in OUSTER_PACKETS for r in use):
        from .ouster import OusterDecoder

        try:
            ouster = OusterDecoder(metadata)
        except (ValueError, OSError) as e:
            rep.problem(f"{path}: the Ouster metadata {metadata if not isinstance(metadata, dict) else ''} cannot "
                        f"be used ({e})")
    imu_dec = None
    if "imu" in use and rec.topics[use["imu"]].msgtype in OUSTER_PACKETS:
        if ouster is None:
            rep.problem(f"{path}: --imu {use.pop('imu')}: Ouster IMU packets need the sensor's metadata JSON "
                        "(--metadata)")
        else:
            from .ouster import IMU_BYTES

            imu_dec = ouster

    # pass 1: telemetry, transforms and every topic's stamps against its log times
    tree = FrameTree()
    offsets: dict[str, list[float]] = defaultdict(list)
    gnss_rows, odom_rows, imu_rows, imu_q_rows = [], [], [], []
    frames: dict[str, str] = {}
    ptype = rec.topics[use["points"]].msgtype
    telemetry_topics = [use[r] for r in ("imu", "gnss", "odom") if r in use]
    for topic, ns, msg in rec.messages(tf_topics + telemetry_topics + [use["points"]]):
        if topic in tf_topics:
            tree.add_tf_message(msg)
            continue
        if imu_dec is not None and topic == use["imu"]:  # ouster_ros IMU packets (48 bytes + ouster_ros' one)
            try:
                sample = imu_dec.decode_imu(bytes(msg.buf)[:IMU_BYTES], ns * 1e-9)
            except ValueError as e:
                if not rep.counters["imu_packets_bad"]:
                    rep.problem(f"{path}: {topic}: an Ouster IMU packet does not decode ({e}); skipped")
                rep.counters["imu_packets_bad"] += 1
                continue
            offsets[topic].append(0.0)
            imu_rows.append((sample.t, *sample.gyro, *sample.accel))
            continue
        st = _msg_stamp(msg)
        if st is None:
            st = ns * 1e-9  # an unstamped message is placed at its log time
        offsets[topic].append(ns * 1e-9 - st)
        header = getattr(msg, "header", None)
        frames.setdefault(topic, header.frame_id.lstrip("/") if header is not None else "")
        if topic == use["points"]:
            continue
        if topic == use.get("gnss"):
            if int(msg.status.status) < 0 or not (np.isfinite(msg.latitude) and np.isfinite(msg.longitude)):
                rep.counters["gnss_no_fix"] += 1
                continue
            alt = msg.altitude if np.isfinite(msg.altitude) else 0.0
            gnss_rows.append((st, msg.latitude, msg.longitude, alt, NAVSAT_FIX_QUALITY.get(int(msg.status.status), 1)))
        elif topic == use.get("odom"):
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            frames["odom_child"] = msg.child_frame_id.lstrip("/")
            odom_rows.append((st, p.x, p.y, p.z, q.w, q.x, q.y, q.z))
        elif topic == use.get("imu"):
            w, a, q = msg.angular_velocity, msg.linear_acceleration, msg.orientation
            imu_rows.append((st, w.x, w.y, w.z, a.x, a.y, a.z))
            if msg.orientation_covariance[0] >= 0 and abs(math.sqrt(q.w**2 + q.x**2 + q.y**2 + q.z**2) - 1) < 0.1:
                imu_q_rows.append((st, q.w, q.x, q.y, q.z))

    # the clocks: header stamps where the topics agree, else each topic moved onto the recorder's clock
    med = {tp: float(np.median(v)) for tp, v in offsets.items()}
    shift = {tp: 0.0 for tp in med}
    if med and max(med.values()) - min(med.values()) > CLOCK_TOLERANCE_S:
        shift = med
        rep.clock = "log times (the topics' stamps disagree: " + ", ".join(
            f"{tp} {v:+.3f} s" for tp, v in sorted(med.items())) + ")"
        log.info("%s: stamps of different clocks; each topic moved by its median log − stamp", path)

    def on_clock(series: PoseSeries | None, topic: str) -> PoseSeries | None:
        if series is not None:
            series.t = series.t + shift.get(topic, 0.0)
        return series

    gnss_s = on_clock(_series(gnss_rows), use.get("gnss", ""))
    odom_s = on_clock(_series(odom_rows, frames.get("odom_child", "")), use.get("odom", ""))
    imu_s = on_clock(_series(imu_rows, frames.get(use.get("imu", ""), "")), use.get("imu", ""))
    imu_q = on_clock(_series(imu_q_rows, frames.get(use.get("imu", ""), "")), use.get("imu", ""))

    # the body frame and the LiDAR's mount in it
    lidar_frame = frames.get(use["points"], "")
    body = body_frame or (odom_s.frame if odom_s is not None else "") or (imu_s.frame if imu_s is not None else "") \
        or tree.root(lidar_frame) or lidar_frame
    mount = tree.transform(body, lidar_frame) if lidar_frame else None
    if mount is None:
        if body != lidar_frame:
            rep.problem(f"{path}: no transform from {lidar_frame!r} to the body frame {body!r} in /tf_static: "
                        "the LiDAR is taken to sit at the body's origin, unrotated")
        mount = (np.eye(3), np.zeros(3))
    mount_offset, mount_rpy = mount[1], rpy_from_rotation(mount[0])
    rep.mount = (f"{lidar_frame or '?'} in {body or '?'}: offset {np.round(mount_offset, 4).tolist()} m, "
                 f"rpy {np.round(np.degrees(mount_rpy), 2).tolist()}°")

    # positions: GNSS, else odometry, else standing still at the zero
    if geo_zero is None:
        if gnss_s is not None:
            geo_zero = tuple(float(v) for v in gnss_s.values[0, :3])
        else:
            from aerotwin.core.scenario import SCENARIO

            geo_zero = tuple(SCENARIO.geo_zero)
    geo_zero = tuple(float(v) for v in geo_zero)

    def attitude_of(source: str, t_att: np.ndarray, R_world_src: np.ndarray):
        """World attitude of the body from a source's orientation in its own frame."""
        T = tree.transform(source, body) if source and source != body else None
        R = R_world_src if T is None else R_world_src @ T[0]
        return t_att, rpy_from_rotation(R)

    if odom_s is not None:
        att_t, att = attitude_of(odom_s.frame, odom_s.t, quaternion_to_rotation(odom_s.values[:, 3:7]))
        truth = "odometry (nav_msgs/Odometry)"
    elif imu_q is not None and len(imu_q.t) >= 2:
        att_t, att = attitude_of(imu_q.frame, imu_q.t, quaternion_to_rotation(imu_q.values))
        truth = "IMU orientation"
    elif imu_s is not None and len(imu_s.t) >= 2:
        ahrs = complementary_attitude(imu_s.t, imu_s.values[:, :3], imu_s.values[:, 3:])
        att_t, att = attitude_of(imu_s.frame, imu_s.t, rotation_zyx(ahrs))
        truth = "IMU gyro + accelerometer (complementary filter)"
    else:
        att_t, att, truth = None, None, "none"
    def lever_arm(frame: str, t: np.ndarray, p: np.ndarray, R_world_frame=None) -> np.ndarray:
        """Body positions from a source's positions of its own ``frame`` (a GNSS antenna, the odometry's child):
        p_body = p_frame + R_world_frame · (body in frame), with the attitude at those times where the source
        has none of its own. Unchanged where /tf_static does not connect the frames."""
        T = tree.transform(frame, body) if frame and body and frame != body else None
        if T is None or not np.any(T[1]):
            return p
        if R_world_frame is None:
            if att_t is None:
                rep.problem(f"{path}: the {frame!r} → {body!r} lever arm needs an attitude source; not applied")
                return p
            a = np.unwrap(att, axis=0)
            R_body = rotation_zyx(np.stack([np.interp(t, att_t, a[:, k]) for k in range(3)], 1))
            R_world_frame = R_body @ T[0].T  # R_world_frame = R_world_body · R_body_frame
        return p + np.einsum("nij,j->ni", R_world_frame, T[1])

    if gnss_s is not None:
        pos_t = gnss_s.t
        pos = geodetic_to_enu(gnss_s.values[:, 0], gnss_s.values[:, 1], gnss_s.values[:, 2], geo_zero).reshape(-1, 3)
        pos = lever_arm(frames.get(use["gnss"], ""), pos_t, pos)
        fix_q = gnss_s.values[:, 3].astype(int)
        truth = f"GNSS (sensor_msgs/NavSatFix) positions, attitude: {truth}"
    elif odom_s is not None:
        pos_t, fix_q = odom_s.t, np.zeros(len(odom_s.t), int)
        pos = lever_arm(odom_s.frame, pos_t, odom_s.values[:, :3], quaternion_to_rotation(odom_s.values[:, 3:7]))
        truth = "odometry (nav_msgs/Odometry): positions and attitude"
    else:
        pos_t, pos, fix_q = None, None, None
        truth = f"no position source (standing at the zero), attitude: {truth}"

    # the poses on one time base (every source's samples): deskew interpolates between them
    sample_t = [x for x in (pos_t, att_t) if x is not None]
    base_t = np.unique(np.concatenate(sample_t)) if sample_t else np.zeros(0)

    def poses_at(t):
        position = np.zeros((len(t), 3)) if pos_t is None else \
            np.stack([np.interp(t, pos_t, pos[:, k]) for k in range(3)], 1)
        if att_t is None:
            return position, np.zeros((len(t), 3))
        a = np.unwrap(att, axis=0)
        return position, np.stack([np.interp(t, att_t, a[:, k]) for k in range(3)], 1)

    base_pos, base_att = poses_at(base_t)

    # pass 2: the points, one sweep per cloud / rotation, each deskewed as it comes (only its points are kept)
    p_shift = shift.get(use["points"], 0.0)
    scan_span: list[float] = []
    n_outside = 0
    for sw in _sweeps(rec, use["points"], ptype, calibration, ouster, rep, path):
        if not len(sw.t):
            continue
        sw.t = sw.t + p_shift
        if len(base_t) and not (base_t[0] - EXTRAPOLATE_S <= sw.t.min() and sw.t_ref() <= base_t[-1] + EXTRAPOLATE_S):
            n_outside += 1
            continue
        pts = deskew(sw, base_t, base_pos, base_att, mount_offset, mount_rpy) if deskew_scans and len(base_t) >= 2 \
            else sw.xyz
        scans.append((sw.t_ref(), np.ascontiguousarray(pts, np.float32)))
        scan_span += [float(sw.t.min()), sw.t_ref()]
        rep.points += len(pts)
    if n_outside:
        rep.problem(f"{path}: {n_outside} scans of {use['points']} lie more than {EXTRAPOLATE_S} s outside the "
                    f"telemetry ({base_t[0]:.3f}..{base_t[-1]:.3f} s): dropped")
    for topic, n in rec.errors.items():
        rep.problem(f"{path}: {topic}: {n} messages did not deserialise (skipped)")
    if not scans:
        raise ValueError(f"{path}: {use['points']}: no scan with returns" + (" within the telemetry's time span"
                                                                             if n_outside else ""))

    # the telemetry: every source's samples, and each scan's first and last point time
    t_all = np.unique(np.concatenate([base_t, np.asarray(scan_span)]))
    position, attitude = poses_at(t_all)
    fix = np.zeros(len(t_all), int) if fix_q is None else \
        fix_q[np.clip(np.searchsorted(pos_t, t_all, side="right") - 1, 0, len(pos_t) - 1)]
    track = Track(geo_zero, t_all, position, attitude, finite_difference_velocity(t_all, position), fix,
                  scans=sorted(scans, key=lambda s: s[0]), mount_offset=np.asarray(mount_offset, float),
                  mount_rpy=np.asarray(mount_rpy, float), truth=truth)
    rep.scans = len(track.scans)
    rep.telemetry_samples = len(t_all)
    return track, rep


def _sweeps(rec: Recording, topic: str, ptype: str, calibration, ouster, rep: ImportReport, path) -> Iterator:
    """Sweeps of the points topic (times on the topic's stamp clock); ``ouster``: the OusterDecoder of the
    sensor's metadata (None: Ouster packets cannot be decoded)."""
    from .sweeps import Sweep, SweepAssembler

    if ptype == POINTCLOUD2:
        n_bad = 0
        for _t, _ns, msg in rec.messages([topic]):
            try:
                c = decode_pointcloud2(msg)
            except CloudLayoutError as e:
                if not n_bad:
                    rep.problem(f"{path}: {topic}: a PointCloud2 of an unreadable layout ({e}); skipped")
                n_bad += 1
                rep.counters["clouds_bad_layout"] += 1
                continue
            rep.counters["no_returns"] += c.n_nan + c.n_zero
            rep.no_returns += c.n_nan + c.n_zero
            yield Sweep(c.t, c.xyz, c.intensity, c.ring, c.frame_id)
        if n_bad > 1:
            rep.problem(f"{path}: {topic}: {n_bad} PointCloud2 messages of an unreadable layout skipped in all")
        return
    if ptype == VELODYNE_SCAN:
        from .velodyne import VelodyneDecoder

        dec = VelodyneDecoder(calibration)
        asm = None
        for _t, _ns, msg in rec.messages([topic]):
            payloads = [bytes(pk.data) for pk in msg.packets]
            errors: list[str] = []
            # one message is a rotation's packets: decoded as one batch; a bad packet is dropped alone
            pts = dec.decode_each(payloads, [stamp_seconds(pk.stamp) for pk in msg.packets], errors)
            if errors:
                if not rep.counters["packets_bad"]:
                    rep.problem(f"{path}: {topic}: a Velodyne packet does not decode ({errors[0]}); skipped")
                rep.counters["packets_bad"] += len(errors)
            if len(pts) == 0:
                continue
            if asm is None:
                asm = SweepAssembler(dec.product or "Velodyne")
            yield from asm.add(pts)
        if asm is not None:
            yield from asm.flush()
        return
    # ouster_ros lidar packets
    if ouster is None:
        rep.problem(f"{path}: {topic}: Ouster packets need the sensor's metadata JSON (--metadata); "
                    "the recording does not carry it")
        return
    dec = ouster
    asm = SweepAssembler(dec.product or "Ouster")
    size = dec.info.packet_bytes
    batch: list[bytes] = []
    t_host: list[float] = []

    def decode():
        errors: list[str] = []
        pts = dec.decode_each(batch, t_host, errors)
        if errors:
            if not rep.counters["packets_bad"]:
                rep.problem(f"{path}: {topic}: an Ouster lidar packet does not decode ({errors[0]}); skipped")
            rep.counters["packets_bad"] += len(errors)
        batch.clear(), t_host.clear()
        return asm.add(pts) if len(pts) else []

    for _t, ns, msg in rec.messages([topic]):
        buf = bytes(msg.buf)
        # ouster_ros sizes its buffer one byte past the packet (os_node's packet_bytes + 1): that byte is not data
        batch.append(buf[:size] if len(buf) == size + 1 else buf)
        t_host.append(ns * 1e-9)  # a PacketMsg has no header: the recorder's time fixes the sensor clock's epoch
        if len(batch) >= OUSTER_BATCH:
            yield from decode()
    if batch:
        yield from decode()
    yield from asm.flush()


def metadata_from_topic(rec: Recording) -> dict | None:
    """The sensor metadata JSON that ouster_ros 2 publishes (std_msgs/String on ``…/metadata``), if recorded."""
    import json

    for name, tp in rec.topics.items():
        if tp.msgtype == "std_msgs/msg/String" and name.rstrip("/").endswith("metadata") and not tp.problem:
            for _t, _ns, msg in rec.messages([name]):
                try:
                    return json.loads(msg.data)
                except ValueError:
                    log.warning("%s: %s: not JSON metadata", rec.path, name)
                    return None
    return None


def main(argv: list[str] | None = None) -> int:
    import sys

    p = argparse.ArgumentParser(prog="aerotwin import rosbag", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", help="a ROS 1 .bag, a rosbag2 folder (sqlite3 / MCAP) or a ROS-encoded .mcap")
    p.add_argument("output", nargs="?", help="the MCAP file to write (not with --list)")
    p.add_argument("--list", action="store_true", help="print the topics, their types and message counts, and exit")
    p.add_argument("--points", help="the LiDAR topic: sensor_msgs/PointCloud2, velodyne_msgs/VelodyneScan or "
                   "ouster_ros/PacketMsg lidar packets")
    p.add_argument("--imu", help="sensor_msgs/Imu topic (attitude where there is no odometry)")
    p.add_argument("--gnss", help="sensor_msgs/NavSatFix topic (positions and the geographic zero)")
    p.add_argument("--odom", help="nav_msgs/Odometry topic (attitude; positions where there is no GNSS)")
    p.add_argument("--body-frame", default=None, help="the body frame of the telemetry; default: the odometry's "
                   "child frame, else the IMU's frame, else the root of the LiDAR's /tf_static tree")
    p.add_argument("--calibration", default=None, help="Velodyne: db.xml or nebula/ROS calibration YAML (default: "
                   "the product's documented angles)")
    p.add_argument("--metadata", default=None, help="Ouster: the sensor's metadata JSON (packets need it)")
    p.add_argument("--no-deskew", action="store_true", help="write each scan as recorded (no motion correction)")
    p.add_argument("--fleet", default="field", help="fleet of the written keys")
    p.add_argument("--drone", default="d0", help="drone of the written keys")
    p.add_argument("--geo-zero", default="", help="lat,lon,h of the world frame; default: the first GNSS fix, "
                   "else the sim's zero")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.list:
        try:
            print("\n".join(list_recording(args.input)))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        return 0
    if not args.output or not args.points:
        p.error("give OUT.mcap and --points TOPIC (or --list)")
    zero = [float(v) for v in args.geo_zero.split(",")] if args.geo_zero else None
    try:
        track, rep = read_rosbag(args.input, args.points, args.imu, args.gnss, args.odom, zero, args.calibration,
                                 args.metadata, args.body_frame, not args.no_deskew)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    n_tel, n_scan = write_track(track, args.output, args.fleet, args.drone, f"rosbag:{Path(args.input).name}")
    print(f"{args.output}: {n_tel} telemetry + {n_scan} scans ({rep.points} points, {rep.no_returns} no-returns "
          f"dropped), {track.t[-1] - track.t[0]:.3f} s, geo zero {track.geo_zero}")
    print(f"  poses: {track.truth}; clock: {rep.clock}; mount: {rep.mount}")
    for line in rep.problems:
        print(f"  problem: {line}")
    return 0
