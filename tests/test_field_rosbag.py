"""``aerotwin import rosbag`` on the shared real recordings, each against an oracle:

- the ROS 1 MCAP's PointCloud2 (Ouster OS1-64, 64 × 2048 organised) against a hand-written ROS 1 deserialiser of
  the raw MCAP records (the documented PointCloud2 layout, struct by struct): the same returns, times, rings;
- the same clouds through a ROS 1 ``.bag``, a rosbag2 folder in MCAP storage and a bare ROS 2 MCAP (written here
  with rosbags from the real clouds): the same points as the ROS 1 MCAP path;
- PointCloud2 layouts the drivers use (float64, big-endian, padded points and rows, unorganised, NaN no-returns,
  float seconds ``time``) built from the real points: the same returns;
- the VLP-32C VelodyneScan rosbag2 (no embedded definitions) against SENSORS' decoder on the packet bytes read
  straight from its sqlite file (a hand-written CDR reader), an independent per-rotation return count, and the
  VLP-32C's documented geometry (laser 0 at −25°, the top laser at +15°);
- the mount from ``/tf_static`` against the transforms composed by hand; ``--list`` against the mcap library's
  summary / the bag's metadata.yaml;
- bad input built from the real files: a topic that does not exist, an unknown type without a definition, a
  definition that does not parse, a cloud of an unreadable layout, a truncated message: one line naming the file
  and topic, the rest imported, ``--list`` still works;
- the imported scans replayed into a real processor (a subprocess on a real zenoh router): its map/cloud holds
  the scans' points where the recorded poses put them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sqlite3
import struct
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, client_session, need_data, wait_for
from support.services import start_service, stop_service

OUSTER = ("f_3d_lidar_recordings", "ouster_os1_64_ros1.mcap")
VLP32 = ("f_3d_lidar_recordings", "vlp32_velodynescan_rosbag2")
VLP32_CAL = ("f_3d_lidar_recordings", "vlp32_nebula_calibration.yaml")
POINTS, IMU_TOPIC, VSCAN = "/os1_cloud_node/points", "/os1_cloud_node/imu", "/sensing/lidar/front/velodyne_packets"


# ---------------------------------------------------------------- oracles: hand-written decoders

class _Buf:
    """Little-endian reader of a serialised ROS 1 message (the ROS 1 wire format: no alignment)."""

    def __init__(self, data: bytes):
        self.b, self.o = memoryview(data), 0

    def take(self, fmt: str):
        v = struct.unpack_from("<" + fmt, self.b, self.o)
        self.o += struct.calcsize("<" + fmt)
        return v if len(v) > 1 else v[0]

    def string(self) -> str:
        n = self.take("I")
        s = bytes(self.b[self.o:self.o + n]).decode()
        self.o += n
        return s

    def blob(self) -> bytes:
        n = self.take("I")
        s = bytes(self.b[self.o:self.o + n])
        self.o += n
        return s


def ros1_pointcloud2(raw: bytes) -> dict:
    """sensor_msgs/PointCloud2 (ROS 1): Header{seq, stamp, frame_id}, height, width, PointField[] {name, offset,
    datatype, count}, is_bigendian, point_step, row_step, uint8[] data, is_dense."""
    b = _Buf(raw)
    _seq, sec, nsec = b.take("III")
    frame = b.string()
    h, w = b.take("II")
    fields = {}
    for _ in range(b.take("I")):
        name = b.string()
        off, dt, cnt = b.take("IBI")
        fields[name] = (off, dt, cnt)
    big = b.take("B")
    step, row = b.take("II")
    data = b.blob()
    return dict(stamp=sec + nsec * 1e-9, frame=frame, h=h, w=w, fields=fields, big=big, step=step, row=row, data=data)


def oracle_returns(cloud: dict) -> dict:
    """Every point's x, y, z, t, ring by struct at the offsets the message's own fields give; returns only
    (finite and not 0, 0, 0)."""
    assert not cloud["big"]
    f = cloud["fields"]
    assert f["x"][1] == 7 and f["t"][1] == 6 and f["ring"][1] == 2  # float32 xyz, uint32 t, uint8 ring
    rows = []
    for r in range(cloud["h"]):
        for c in range(cloud["w"]):
            o = r * cloud["row"] + c * cloud["step"]
            x, y, z = struct.unpack_from("<fff", cloud["data"], o + f["x"][0])
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) or (x == 0 and y == 0 and z == 0):
                continue
            t = struct.unpack_from("<I", cloud["data"], o + f["t"][0])[0]
            ring = cloud["data"][o + f["ring"][0]]
            rows.append((x, y, z, t, ring))
    a = np.array(rows, dtype=np.float64)
    return dict(xyz=a[:, :3].astype(np.float32), t=cloud["stamp"] + a[:, 3] * 1e-9, ring=a[:, 4].astype(int))


def raw_ros1_messages(path, topic):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(m.log_time, m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


def cdr_velodyne_scans(db3) -> list[list[tuple[float, bytes]]]:
    """velodyne_msgs/VelodyneScan rows of the rosbag2 sqlite file, by hand (CDR little-endian, 4-byte
    encapsulation header, fields aligned to their size from the header's end): Header{Time{int32 sec, uint32
    nanosec}, string frame_id}, sequence<VelodynePacket{Time stamp, uint8[1206] data}>."""
    con = sqlite3.connect(f"file:{db3}?mode=ro", uri=True)
    out = []
    for (data,) in con.execute("SELECT data FROM messages ORDER BY timestamp"):
        b = memoryview(data)[4:]
        o = 8
        n = struct.unpack_from("<I", b, o)[0]
        o += 4 + n
        o = (o + 3) & ~3
        count = struct.unpack_from("<I", b, o)[0]
        o += 4
        pk = []
        for _ in range(count):
            o = (o + 3) & ~3
            sec, nsec = struct.unpack_from("<iI", b, o)
            o += 8
            pk.append((sec + nsec * 1e-9, bytes(b[o:o + 1206])))
            o += 1206
        out.append(pk)
    con.close()
    return out


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def ouster_mcap():
    return need_data(*OUSTER)


@pytest.fixture(scope="module")
def ouster_oracle(ouster_mcap):
    return [(ns, oracle_returns(ros1_pointcloud2(raw))) for ns, raw in raw_ros1_messages(ouster_mcap, POINTS)]


@pytest.fixture(scope="module")
def ouster_raw(ouster_mcap):
    from aerotwin.field.rosbag_import import read_rosbag

    return read_rosbag(ouster_mcap, POINTS, imu=IMU_TOPIC, deskew_scans=False)


def _ros1_to_ros2(obj, ts2):
    """A rosbags ROS 1 message object as the ROS 2 (Humble) type of the same name (ROS 1 Header's seq dropped)."""
    name = getattr(obj, "__msgtype__", None)
    if name is None:
        return obj
    if isinstance(obj, list):
        return [_ros1_to_ros2(o, ts2) for o in obj]
    cls = ts2.types[name]
    kw = {}
    for fname, _desc in ts2.fielddefs[name][1]:
        v = getattr(obj, fname)
        kw[fname] = [_ros1_to_ros2(x, ts2) for x in v] if isinstance(v, list) else _ros1_to_ros2(v, ts2)
    return cls(**kw)


@pytest.fixture(scope="module")
def ros2_messages(ouster_mcap):
    """The MCAP's clouds, IMU and /tf_static as ROS 2 message objects with their log times."""
    from rosbags.typesys import Stores, get_typestore

    from aerotwin.field.rosbag_import import open_recording

    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    rec = open_recording(ouster_mcap)
    out = [(t, ns, _ros1_to_ros2(m, ts2)) for t, ns, m in rec.messages([POINTS, IMU_TOPIC, "/tf_static"])]
    return ts2, out, {t: rec.topics[t].msgtype for t in (POINTS, IMU_TOPIC, "/tf_static")}


def write_rosbag2(path, ts2, messages, types, storage="mcap", extra=()):
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, ty, typestore=ts2) for t, ty in types.items()}
        for topic, msgtype, msgdef in extra:  # topics of types the bag does not define
            conns[topic] = w.add_connection(topic, msgtype, msgdef=msgdef, rihs01="RIHS01_" + "0" * 64)
        for topic, ns, msg in messages:
            w.write(conns[topic], ns, ts2.serialize_cdr(msg, types[topic]) if not isinstance(msg, bytes) else msg)


def _same_scans(a, b, atol=0.0, times=True):
    """Same points (and stamps: not where one import has fewer topics, so another clock)."""
    assert len(a.scans) == len(b.scans)
    for (ta, pa), (tb, pb) in zip(a.scans, b.scans):
        assert not times or ta == pytest.approx(tb, abs=1e-6)
        np.testing.assert_allclose(pa, pb, atol=atol)


# ---------------------------------------------------------------- --list

def test_list_prints_topics_types_and_counts(ouster_mcap, capsys):
    import yaml
    from mcap.reader import make_reader

    from aerotwin.field.rosbag_import import main

    assert main([str(ouster_mcap), "--list"]) == 0
    out = capsys.readouterr().out
    with open(ouster_mcap, "rb") as f:
        s = make_reader(f).get_summary()
    counts: dict[str, int] = {}
    for cid, ch in s.channels.items():
        counts[ch.topic] = counts.get(ch.topic, 0) + s.statistics.channel_message_counts[cid]
    for cid, ch in s.channels.items():
        pkg, name = s.schemas[ch.schema_id].name.split("/")
        line = next(ln for ln in out.splitlines() if ln.split()[:1] == [ch.topic])
        assert line.split()[1:3] == [f"{pkg}/msg/{name}", str(counts[ch.topic])], line
    assert "unreadable" not in out

    bag = need_data(*VLP32)
    assert main([str(bag), "--list"]) == 0
    out = capsys.readouterr().out
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    for t in meta["topics_with_message_count"]:
        line = next(ln for ln in out.splitlines() if ln.split()[:1] == [t["topic_metadata"]["name"]])
        assert line.split()[1:3] == [t["topic_metadata"]["type"], str(t["message_count"])]
    assert "sqlite3" in out and "unreadable" not in out  # VelodyneScan read by its documented definition


# ---------------------------------------------------------------- PointCloud2

def test_mcap_pointcloud2_against_a_hand_written_ros1_decode(ouster_raw, ouster_oracle, tmp_path):
    """Every return of both clouds, its time and ring, as the documented layout gives them; written to the
    output MCAP as Scans of exactly those points."""
    from aerotwin.bus_schema import Scan
    from aerotwin.field.importers import write_track
    from aerotwin.field.mcap_io import read_recording
    from aerotwin.field.pointcloud2 import decode_pointcloud2
    from aerotwin.field.rosbag_import import open_recording

    track, rep = ouster_raw
    assert rep.scans == len(ouster_oracle) == 2 and not rep.problems
    # decode_pointcloud2 on its own: points, per-point times (stamp + t ns), rings
    rec = open_recording(need_data(*OUSTER))
    for (_t, _ns, msg), (_ns2, want) in zip(rec.messages([POINTS]), ouster_oracle):
        c = decode_pointcloud2(msg)
        np.testing.assert_array_equal(c.xyz, want["xyz"])
        np.testing.assert_allclose(c.t, want["t"], atol=1e-7)
        np.testing.assert_array_equal(c.ring, want["ring"])
        assert c.n_points == 64 * 2048 and c.n_points - c.n_nan - c.n_zero == len(want["xyz"])
    # the import: one Scan per cloud, its points those returns, stamped at its last point's time moved onto the
    # recorder's clock (this MCAP's IMU stamps count from the sensor's boot, its clouds' from another epoch)
    out = tmp_path / "o.mcap"
    n_tel, n_scan = write_track(track, out, "bags", "d0")
    scans = [Scan.decode(p) for k, _ns, p in read_recording(out) if k.endswith("/scan")]
    assert n_scan == len(scans) == 2
    for s, (log_ns, want) in zip(scans, ouster_oracle):
        np.testing.assert_array_equal(s.points, want["xyz"])
        assert abs(log_ns * 1e-9 - s.t) < 0.2  # on the recorder's clock, within a rotation of when it was logged
    assert rep.clock.startswith("log times")


def test_mount_from_tf_static_composed_by_hand(ouster_raw):
    """/tf_static: os1_sensor → os1_imu (translation, identity) and os1_sensor → os1_lidar (translation, 180° about
    z). The body is the IMU's frame, so the LiDAR sits at t_lidar − t_imu, turned 180° in yaw."""
    track, _ = ouster_raw
    t_imu, t_lidar = np.array([0.006253, -0.011775, 0.007645]), np.array([0.0, 0.0, 0.03618])
    np.testing.assert_allclose(track.mount_offset, t_lidar - t_imu, atol=1e-9)
    np.testing.assert_allclose(np.cos(track.mount_rpy[:2]), 1.0, atol=1e-9)
    assert abs(abs(track.mount_rpy[2]) - math.pi) < 1e-9


def test_deskew_moves_points_by_no_more_than_the_imu_turned(ouster_mcap, ouster_raw):
    """With the IMU's rates the deskewed points differ from the raw ones by at most what the body can have turned
    between a point's time and the scan's end: (max |ω| + the AHRS correction) · Δt · range."""
    from aerotwin.field.rosbag_import import AHRS_GAIN, read_rosbag

    raw_track, _ = ouster_raw
    track, rep = read_rosbag(ouster_mcap, POINTS, imu=IMU_TOPIC)
    rec_w = []
    from aerotwin.field.rosbag_import import open_recording

    for _t, _ns, m in open_recording(ouster_mcap).messages([IMU_TOPIC]):
        rec_w.append(np.linalg.norm([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]))
    w_max = max(rec_w) + AHRS_GAIN * 0.05  # the tilt error after averaging the first 20 samples: < 0.05 rad
    assert "complementary" in track.truth
    moved_any = False
    for (t, p), (_t2, p_raw) in zip(track.scans, raw_track.scans):
        d = np.linalg.norm(p - p_raw, axis=1)
        bound = w_max * 0.11 * np.linalg.norm(p_raw, axis=1) + 1e-4  # a rotation lasts 0.1 s at 10 Hz
        assert (d <= bound).all()
        moved_any |= bool(d.max() > 1e-4)
    assert moved_any  # the IMU did turn a little (gyro bias): deskew is applied


def test_same_points_through_ros1_bag_rosbag2_mcap_and_ros2_mcap(ouster_mcap, ouster_raw, ros2_messages, tmp_path):
    """A rosbag2 in MCAP storage and a ROS 1 .bag written from the real clouds, and the bare ROS 2 MCAP inside the
    rosbag2 folder, import to the same scans as the ROS 1 MCAP."""
    from rosbags.rosbag1 import Writer as Writer1

    from aerotwin.field.rosbag_import import list_recording, read_rosbag

    ts2, msgs, types = ros2_messages
    bag2 = tmp_path / "ouster_rosbag2"
    write_rosbag2(bag2, ts2, msgs, types, storage="mcap")
    bag1 = tmp_path / "ouster.bag"
    from mcap.reader import make_reader

    with open(ouster_mcap, "rb") as f, Writer1(bag1) as w:
        conns = {}
        for sc, ch, m in make_reader(f).iter_messages(topics=[POINTS, IMU_TOPIC, "/tf_static"]):
            if ch.topic not in conns:
                pkg, name = sc.name.split("/")
                conns[ch.topic] = w.add_connection(ch.topic, f"{pkg}/msg/{name}", msgdef=sc.data.decode(),
                                                   md5sum=ch.metadata["md5sum"])
            w.write(conns[ch.topic], m.log_time, m.data)
    ref, _ = ouster_raw
    bare = next(bag2.glob("*.mcap"))
    for path, kind in ((bag2, "rosbag2 (MCAP storage)"), (bag1, "ROS 1 bag"), (bare, "MCAP (ROS 2 encoding)")):
        assert kind in list_recording(path)[0]
        track, rep = read_rosbag(path, POINTS, imu=IMU_TOPIC, deskew_scans=False)
        assert not rep.problems, rep.problems
        _same_scans(track, ref)
        np.testing.assert_allclose(track.mount_offset, ref.mount_offset)


def _pc2(ts2, like, xyz, extra_fields=(), dtype="<f4", point_step=None, row_pad=0, height=1, big=False):
    """A ROS 2 PointCloud2 of ``xyz`` (+ (name, numpy dtype code, PointField datatype, values) fields) in the given
    layout: float32/float64, padded points and rows, organised or not, either byte order."""
    PF = ts2.types["sensor_msgs/msg/PointField"]
    order = ">" if big else "<"
    names, formats, offsets, fields = [], [], [], []
    off = 0
    for name, code, dt, _v in [("x", dtype[1:], 7 if dtype[-1] == "4" else 8, None),
                               ("y", dtype[1:], 7 if dtype[-1] == "4" else 8, None),
                               ("z", dtype[1:], 7 if dtype[-1] == "4" else 8, None), *extra_fields]:
        names.append(name), formats.append(order + code), offsets.append(off)
        fields.append(PF(name=name, offset=off, datatype=dt, count=1))
        off += np.dtype(code).itemsize + 2  # two bytes of padding after every field
    step = point_step or off + 4
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    n = len(xyz)
    width = n // height
    a = np.zeros(n, dt)
    for k, name in enumerate("xyz"):
        a[name] = xyz[:, k]
    for name, _code, _dt, v in extra_fields:
        a[name] = v
    rows = a.view(np.uint8).reshape(height, width * step)
    rows = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], 1)
    return ts2.types["sensor_msgs/msg/PointCloud2"](
        header=like.header, height=height, width=width, fields=fields, is_bigendian=big, point_step=step,
        row_step=width * step + row_pad, data=rows.reshape(-1).copy(), is_dense=False)


def test_pointcloud2_layouts_the_drivers_use(ros2_messages, ouster_oracle):
    """The real returns, with NaN rows for no-returns, in other layouts: float64, big-endian, padded points and
    rows, organised 4 × N/4, unorganised; a float32 seconds ``time`` (Velodyne), a float64 absolute ``timestamp``
    in s (Hesai) or ns (Livox), a uint32 ns ``offset_time``; ring as ``ring``/``line``/``channel``: the same returns,
    times and rings back."""
    from aerotwin.field.pointcloud2 import decode_pointcloud2

    ts2, msgs, _ = ros2_messages
    like = next(m for t, _ns, m in msgs if t == POINTS)
    want = ouster_oracle[0][1]
    n = (len(want["xyz"]) // 8) * 8
    xyz = want["xyz"][:n].astype(np.float64)
    nan_rows = np.zeros((n // 4, 3)) + np.nan
    all_xyz = np.concatenate([xyz, nan_rows])
    t_rel = np.concatenate([want["t"][:n] - like.header.stamp.sec - like.header.stamp.nanosec * 1e-9, np.zeros(n // 4)])
    stamp = like.header.stamp.sec + like.header.stamp.nanosec * 1e-9
    ring = np.concatenate([want["ring"][:n], np.zeros(n // 4, int)])
    layouts = [
        dict(dtype="<f8"), dict(dtype="<f4", big=True), dict(dtype="<f8", big=True, point_step=64, row_pad=12),
        dict(dtype="<f4", height=4, row_pad=7),
    ]
    for kw in layouts:
        for tfield, rname in [(("time", "f4", 7, t_rel), "ring"),  # Velodyne: float32 s after the stamp
                              (("timestamp", "f8", 8, stamp + t_rel), "ring"),  # Hesai: float64 s, absolute
                              (("timestamp", "f8", 8, (stamp + t_rel) * 1e9), "line"),  # Livox: float64 ns
                              (("offset_time", "u4", 6, np.round(t_rel * 1e9)), "channel")]:  # uint32 ns after
            msg = _pc2(ts2, like, all_xyz, [tfield, (rname, "u2", 4, ring)], **kw)
            c = decode_pointcloud2(msg)
            assert c.n_nan == n // 4 and c.time_field == tfield[0], kw
            np.testing.assert_allclose(c.xyz, xyz.astype(np.float32), err_msg=str(kw))
            np.testing.assert_allclose(c.t, want["t"][:n], atol=2e-6 if tfield[1] == "f4" else 1e-6)
            np.testing.assert_array_equal(c.ring, want["ring"][:n])


# ---------------------------------------------------------------- VelodyneScan (rosbag2, no definitions)

def test_velodynescan_bag_against_the_decoder_and_the_vlp32c_geometry():
    from aerotwin.field.rosbag_import import read_rosbag
    from aerotwin.field.sweeps import SweepAssembler
    from aerotwin.field.velodyne import VelodyneDecoder

    bag, cal = need_data(*VLP32), need_data(*VLP32_CAL)
    track, rep = read_rosbag(bag, VSCAN, calibration=cal, deskew_scans=False)
    assert not rep.problems, rep.problems
    # the same packet bytes, read from the sqlite file by hand, through SENSORS' decoder and assembler
    scans = cdr_velodyne_scans(next(bag.glob("*.db3")))
    assert [len(s) for s in scans] == [76, 76, 76, 75, 76]
    dec = VelodyneDecoder(cal)
    asm = SweepAssembler("VLP-32C")
    sweeps = []
    for s in scans:
        sweeps += asm.add(dec.decode_batch([p for _t, p in s], [t for t, _p in s]))
    sweeps += asm.flush()
    assert dec.product == "VLP-32C"
    assert len(track.scans) == len(sweeps)
    for (t, pts), sw in zip(track.scans, sweeps):
        assert t == pytest.approx(sw.t_ref(), abs=1e-6)
        np.testing.assert_array_equal(pts, sw.xyz)
    # an independent count: every return (distance ≠ 0) of every block is a point of the import
    assert sum(len(p) for _t, p in track.scans) == sum(block_level_rotations(scans))
    # the VLP-32C's manual: laser 0 at −25°, the highest laser at +15° (vertical offsets are 0 in this file)
    allp = np.concatenate([sw.xyz for sw in sweeps])
    ring = np.concatenate([sw.ring for sw in sweeps])
    elev = np.degrees(np.arctan2(allp[:, 2], np.hypot(allp[:, 0], allp[:, 1])))
    assert np.abs(elev[ring == 0] + 25.0).max() < 0.05
    assert elev.max() == pytest.approx(15.0, abs=0.05)
    # its timing: laser 0 fires once per 55.296 µs firing sequence, so its returns' times differ by multiples of it
    t0 = np.sort(np.concatenate([sw.t[sw.ring == 0] for sw in sweeps]))
    k = np.diff(t0) / 55.296e-6
    assert np.abs(k - np.round(k)).max() < 0.02 and np.round(k).min() >= 1


def _sweep_times(bag, cal):
    from aerotwin.field.rosbag_import import ImportReport, _sweeps, open_recording

    rec = open_recording(bag)
    return [sw.t for sw in _sweeps(rec, VSCAN, rec.topics[VSCAN].msgtype, cal, None, ImportReport(), bag)]


def block_level_rotations(scans) -> list[int]:
    """Returns (distance ≠ 0) per rotation, by hand: every block's 32 distances, a rotation cut where the block
    azimuth falls by more than 180°."""
    per_rot, cur, last_az = [], 0, None
    for s in scans:
        for _t, p in s:
            for b in range(12):
                blk = p[b * 100:(b + 1) * 100]
                assert blk[0:2] == b"\xff\xee"
                az = struct.unpack_from("<H", blk, 2)[0]
                if last_az is not None and az < last_az - 18000:
                    per_rot.append(cur)
                    cur = 0
                last_az = az
                cur += int((np.frombuffer(blk[4:], np.dtype([("d", "<u2"), ("i", "u1")]))["d"] > 0).sum())
    per_rot.append(cur)
    return per_rot


def test_velodynescan_rotations_cut_where_the_blocks_wrap():
    """Per-rotation return counts against the block-level count: equal up to one block (32 returns) at each cut
    (the decoder cuts at the firing within a block, the count at the block). This bag's VLP-32C fires over a
    limited field of view (270° → 90°: one packet steps from 90° to 270° between two blocks): the step is no
    rotation; and a complete rotation spans no more than the 0.1 s of a turn at 600 rpm."""
    from aerotwin.field.rosbag_import import read_rosbag

    bag, cal = need_data(*VLP32), need_data(*VLP32_CAL)
    track, _ = read_rosbag(bag, VSCAN, calibration=cal, deskew_scans=False)
    want = block_level_rotations(cdr_velodyne_scans(next(bag.glob("*.db3"))))
    got = [len(p) for _t, p in track.scans]
    assert len(got) == len(want), (got, want)
    assert all(abs(a - b) <= 64 for a, b in zip(got, want)), (got, want)
    spans = [sw_t.max() - sw_t.min() for sw_t in _sweep_times(bag, cal)[1:-1]]
    assert all(0.05 < s < 0.1 for s in spans), spans


# ---------------------------------------------------------------- bad input

def test_missing_topic_unknown_type_and_bad_definition(ouster_mcap, ouster_raw, ros2_messages, tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from aerotwin.field.rosbag_import import list_recording, main, read_rosbag

    ref, _ = ouster_raw
    # a topic that does not exist: one line naming the file and the topic; the points import without it
    track, rep = read_rosbag(ouster_mcap, POINTS, imu="/no/such/imu", deskew_scans=False)
    assert len(rep.problems) == 1 and str(ouster_mcap) in rep.problems[0] and "/no/such/imu" in rep.problems[0]
    _same_scans(track, ref, times=False)
    # no points topic at all: the CLI says so in one line and exits 1 (no traceback)
    assert main([str(ouster_mcap), str(tmp_path / "x.mcap"), "--points", "/nope"]) == 1
    err = capsys.readouterr().err
    assert "/nope" in err and "Traceback" not in err

    # a rosbag2 with a topic of a type nobody defines, next to the real clouds
    ts2, msgs, types = ros2_messages
    bag = tmp_path / "unknown_type"
    write_rosbag2(bag, ts2, msgs + [("/acme/widget", msgs[0][1], b"\x00\x01\x00\x00\x2a\x00\x00\x00")], types,
                  storage="sqlite3", extra=[("/acme/widget", "acme_msgs/msg/Widget", "")])
    lines = list_recording(bag)
    assert any("/acme/widget" in ln and "unreadable" in ln and "acme_msgs/msg/Widget" in ln for ln in lines)
    track, rep = read_rosbag(bag, POINTS, imu="/acme/widget", deskew_scans=False)
    assert len(rep.problems) == 1 and "/acme/widget" in rep.problems[0] and "no definition" in rep.problems[0]
    _same_scans(track, ref, times=False)

    # the ROS 1 MCAP with the IMU's embedded definition garbled, and one cloud cut short (a truncated record)
    bad = tmp_path / "garbled.mcap"
    with open(ouster_mcap, "rb") as f, open(bad, "wb") as g:
        w = Writer(g)
        w.start(profile="ros1", library="test")
        ids, chans = {}, {}
        n_cloud = 0
        for sc, ch, m in make_reader(f).iter_messages():
            if sc.id not in ids:
                data = b"float64 [oops\n!!" if ch.topic == IMU_TOPIC else sc.data
                ids[sc.id] = w.register_schema(sc.name, sc.encoding, data)
            if ch.id not in chans:
                chans[ch.id] = w.register_channel(ch.topic, ch.message_encoding, ids[sc.id], ch.metadata)
            data = m.data
            if ch.topic == POINTS:
                n_cloud += 1
                if n_cloud == 1:
                    data = data[:len(data) // 3]
            w.add_message(chans[ch.id], m.log_time, data, m.publish_time)
        w.finish()
    lines = list_recording(bad)
    assert any(IMU_TOPIC in ln and "does not parse" in ln for ln in lines)
    assert any(POINTS in ln and "unreadable" not in ln for ln in lines)
    track, rep = read_rosbag(bad, POINTS, imu=IMU_TOPIC, deskew_scans=False)
    assert any(IMU_TOPIC in p and "does not parse" in p for p in rep.problems)
    assert any(POINTS in p and "did not deserialise" in p for p in rep.problems)
    assert len(track.scans) == 1
    np.testing.assert_array_equal(track.scans[0][1], ref.scans[1][1])


def test_pointcloud2_of_an_unreadable_layout_is_skipped_alone(ros2_messages, ouster_raw, tmp_path):
    """Three clouds: one with no z, one whose data is short of height × row_step, one real: one line each, the real
    one imported."""
    from aerotwin.field.rosbag_import import read_rosbag

    ref, _ = ouster_raw
    ts2, msgs, types = ros2_messages
    clouds = [(t, ns, m) for t, ns, m in msgs if t == POINTS]
    no_z = dataclasses.replace(clouds[0][2], fields=[f for f in clouds[0][2].fields if f.name != "z"])
    short = dataclasses.replace(clouds[0][2], data=clouds[0][2].data[:1000])
    others = [(t, ns, m) for t, ns, m in msgs if t != POINTS]
    bag = tmp_path / "bad_layout"
    write_rosbag2(bag, ts2, others + [(POINTS, clouds[0][1] - 2, no_z), (POINTS, clouds[0][1] - 1, short),
                                      clouds[1]], types, storage="sqlite3")
    track, rep = read_rosbag(bag, POINTS, imu=IMU_TOPIC, deskew_scans=False)
    assert rep.counters["clouds_bad_layout"] == 2
    assert any("no 'z' field" in p and POINTS in p and str(bag) in p for p in rep.problems)
    assert len(track.scans) == 1
    np.testing.assert_array_equal(track.scans[0][1], ref.scans[1][1])


# ---------------------------------------------------------------- into the processor

@pytest.fixture
def processor(zenoh_router):
    proc = start_service("processor", zenoh_router, "--fleet", "bags", "--store", "", "--delta-ob", "0.1",
                         "--c-range", "40")
    yield proc
    stop_service(proc)


def test_imported_scans_through_the_processor(zenoh_router, processor, ouster_mcap, tmp_path):
    """``aerotwin import rosbag`` (the CLI, a subprocess) of both shared ROS recordings, as two drones of one fleet
    → replayed onto a real router → the processor's map/cloud holds points of both, each where the recorded pose
    puts a return of the scans (oracle: the scans placed directly with the recorded telemetry)."""
    from scipy.spatial import cKDTree

    from aerotwin.bus_schema import MapPoints, Scan, Telemetry, keys
    from aerotwin.common.bus import query_all
    from aerotwin.core.frames import scan_to_world
    from aerotwin.field.mcap_io import read_recording
    from test_field_replay import _replay, _try_cloud

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    runs = {"os1": [str(ouster_mcap), "--points", POINTS, "--imu", IMU_TOPIC],
            "vlp32": [str(need_data(*VLP32)), "--points", VSCAN, "--calibration", str(need_data(*VLP32_CAL))]}
    outs, direct, n_scans = {}, [], {}
    for drone, args in runs.items():
        out = outs[drone] = tmp_path / f"{drone}.mcap"
        r = subprocess.run([sys.executable, "-m", "aerotwin.cli", "import", "rosbag", args[0], str(out), *args[1:],
                            "--fleet", "bags", "--drone", drone], cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        tel, scans = [], []
        for k, _ns, p in read_recording(out):
            if k.endswith("/scan"):
                scans.append(Scan.decode(p))
            else:
                tel.append(Telemetry.decode(p))
        t = np.concatenate([b.times for b in tel])
        pos, att = np.concatenate([b.position for b in tel]), np.concatenate([b.attitude for b in tel])
        for sc in scans:
            i = np.searchsorted(t, sc.t)
            assert t[i] == sc.t  # the telemetry holds a sample at every scan's time
            direct.append(scan_to_world(sc.points, pos[i], att[i], sc.mount_offset, sc.mount_rpy))
        n_scans[drone] = len(scans)
    assert n_scans["os1"] == 2 and n_scans["vlp32"] >= 4
    direct = np.concatenate(direct)
    steps = {d: 0 for d in runs}
    with client_session(zenoh_router) as s:
        subs = [s.declare_subscriber(keys.step("bags", d), lambda x, d=d: steps.__setitem__(d, steps[d] + 1))
                for d in runs]
        wait_for(lambda: _try_cloud(s, "bags"), timeout=90, what="the processor's map/cloud queryable of bags")
        for out in outs.values():
            _replay(zenoh_router, out)
        wait_for(lambda: all(steps[d] >= n_scans[d] for d in runs), timeout=60, progress=lambda: sum(steps.values()),
                 what=lambda: f"a step for each scan: {n_scans}, got {steps}")
        chunks = [MapPoints.decode(p) for p in query_all(s, keys.map_cloud("bags"), timeout=10)]
        for sub in subs:
            sub.undeclare()
    pts = np.concatenate([np.asarray(c.points) for c in chunks])
    ids = np.concatenate([np.asarray(c.drone_ids) for c in chunks])
    names = chunks[0].drone_names or {}
    who = np.array([names[str(i)] for i in ids])
    assert (who == "os1").sum() > 1000 and (who == "vlp32").sum() > 1000
    d, _ = cKDTree(direct).query(pts)
    assert np.percentile(d, 99) < 0.05


# ---------------------------------------------------------------- ouster_ros packets (from the OS-1-128 capture)

def test_ouster_packets_bag_against_the_decoder(tmp_path):
    """The OS-1-128 capture's lidar and IMU datagrams recorded as ouster_ros does (PacketMsg ``buf`` one byte past
    the packet): the import's sweeps are SENSORS' decoder's on the same payloads; the metadata from --metadata or
    from an ouster_ros 2 ``metadata`` topic (std_msgs/String); without it, one line and no crash."""
    import json

    from rosbags.typesys import Stores, get_typestore

    from aerotwin.field.ouster import OusterDecoder
    from aerotwin.field.pcap import read_datagrams
    from aerotwin.field.rosbag_import import DRIVER_MESSAGES, read_rosbag
    from aerotwin.field.sweeps import SweepAssembler

    pcap = need_data("f_3d_lidar_recordings", "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")
    meta = need_data("f_3d_lidar_recordings", "OS-1-128_v2.3.0_1024x10.json")
    dgrams = [d for d in read_datagrams(pcap) if d.dport in (7502, 7503)]
    from rosbags.typesys import get_types_from_msg

    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    ts2.register(get_types_from_msg(DRIVER_MESSAGES["ouster_ros/msg/PacketMsg"], "ouster_ros/msg/PacketMsg"))
    Pk, Str = ts2.types["ouster_ros/msg/PacketMsg"], ts2.types["std_msgs/msg/String"]
    types = {"/os_node/lidar_packets": "ouster_ros/msg/PacketMsg", "/os_node/imu_packets": "ouster_ros/msg/PacketMsg",
             "/os_node/metadata": "std_msgs/msg/String"}
    msgs = [("/os_node/metadata", int(dgrams[0].t * 1e9) - 1, Str(data=meta.read_text()))]
    msgs += [("/os_node/lidar_packets" if d.dport == 7502 else "/os_node/imu_packets", int(round(d.t * 1e9)),
              Pk(buf=np.frombuffer(d.payload + b"\x00", np.uint8))) for d in dgrams]
    bag = tmp_path / "ouster_packets"
    write_rosbag2(bag, ts2, msgs, types, storage="sqlite3")

    dec = OusterDecoder(meta)
    asm = SweepAssembler(dec.product)
    lidar = [d for d in dgrams if d.dport == 7502]
    want = asm.add(dec.decode_lidar_batch([d.payload for d in lidar], [round(d.t * 1e9) * 1e-9 for d in lidar]))
    want += asm.flush()
    for kw in (dict(metadata=str(meta)), dict()):
        track, rep = read_rosbag(bag, "/os_node/lidar_packets", imu="/os_node/imu_packets", deskew_scans=False, **kw)
        assert not rep.problems, rep.problems
        assert len(track.scans) == len(want) >= 3
        # the sensor's clock is put on the recorder's by its first packet (here an IMU packet, there a lidar
        # one): the same for every scan, within a packet interval
        d = [t - sw.t_ref() for (t, _p), sw in zip(track.scans, want)]
        assert np.ptp(d) < 1e-6 and abs(d[0]) < 0.05
        for (_t, pts), sw in zip(track.scans, want):
            np.testing.assert_array_equal(pts, sw.xyz)
        assert "complementary" in track.truth  # the IMU packets gave the attitude
    # a bag without the metadata topic and no --metadata: one line per packet topic, no crash
    bag2 = tmp_path / "ouster_no_meta"
    write_rosbag2(bag2, ts2, msgs[1:], {k: v for k, v in types.items() if "metadata" not in k}, storage="sqlite3")
    with pytest.raises(ValueError, match="lidar_packets"):
        read_rosbag(bag2, "/os_node/lidar_packets", imu="/os_node/imu_packets")
    assert json.loads(meta.read_text())  # (the metadata file itself is fine)


# ---------------------------------------------------------------- Odometry, NavSatFix, Imu orientation: deskew

def _quat_xyzw(rpy):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", [rpy[2], rpy[1], rpy[0]]).as_quat()  # x, y, z, w


@pytest.mark.parametrize("sources", ["odom", "gnss+odom", "imu-orientation"])
def test_a_moving_sensor_deskewed_by_the_recorded_poses(ros2_messages, ouster_oracle, tmp_path, sources):
    """The real cloud as a moving sensor would record it: each return seen from the pose at its own time (the body
    moves at 3 m/s and turns at 0.5 rad/s; the LiDAR is mounted upside down, 0.2 m above the body, turned 90°, by
    /tf_static). Odometry (and GNSS fixes of an antenna 0.3 m ahead, 0.5 m up at 10 Hz, or the IMU's orientation
    alone, turning in place) recorded beside it: the deskewed scan is the cloud as seen at its end (oracle: the
    motion we applied, computed with scipy's rotations); without deskew it is off by centimetres to decimetres."""
    from scipy.spatial.transform import Rotation
    import pymap3d

    from aerotwin.field.rosbag_import import read_rosbag

    ts2, msgs, _ = ros2_messages
    T = ts2.types
    like = next(m for t, _ns, m in msgs if t == POINTS)
    want = ouster_oracle[0][1]
    P = want["xyz"].astype(np.float64)  # the cloud as seen at the scan's end
    t_pts = want["t"]
    t_end = t_pts.max()
    v = np.zeros(3) if sources == "imu-orientation" else np.array([3.0, 1.0, 0.2])
    rate = 0.5

    def pose(t):
        t = np.asarray(t, float)
        x = np.array([5.0, -2.0, 30.0]) + (t - t_end)[..., None] * v
        rpy = np.stack(np.broadcast_arrays(0.05, -0.03, 0.3 + rate * (t - t_end)), -1)
        return x, Rotation.from_euler("ZYX", rpy[..., ::-1])

    m_off, m_rot = np.array([0.0, 0.0, 0.2]), Rotation.from_euler("ZYX", [np.pi / 2, 0.0, np.pi])
    x_end, R_end = pose(t_end)
    world = R_end.apply(m_rot.apply(P) + m_off) + x_end  # where the returns are
    x_i, R_i = pose(t_pts)
    seen = m_rot.inv().apply(R_i.inv().apply(world - x_i) - m_off)  # what the sensor recorded at each time
    stamp = like.header.stamp.sec + like.header.stamp.nanosec * 1e-9
    cloud = _pc2(ts2, like, seen, [("t", "u4", 6, np.round((t_pts - stamp) * 1e9)), ("ring", "u2", 4, want["ring"])])
    cloud = dataclasses.replace(cloud, header=T["std_msgs/msg/Header"](stamp=like.header.stamp, frame_id="lidar"))

    def header(t, frame):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round(
            (t - int(t)) * 1e9))), frame_id=frame)

    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    q = m_rot.as_quat()
    tf = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=header(stamp, "base_link"), child_frame_id="lidar",
        transform=T["geometry_msgs/msg/Transform"](translation=V3(x=0.0, y=0.0, z=0.2),
                                                   rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))),
        T["geometry_msgs/msg/TransformStamped"](  # the GNSS antenna 0.3 m ahead of and 0.5 m above the body
            header=header(stamp, "base_link"), child_frame_id="gps",
            transform=T["geometry_msgs/msg/Transform"](translation=V3(x=0.3, y=0.0, z=0.5),
                                                       rotation=Q(x=0.0, y=0.0, z=0.0, w=1.0)))])
    antenna = np.array([0.3, 0.0, 0.5])
    out = [("/tf_static", int(stamp * 1e9) - 10**8, tf), (POINTS, int(t_end * 1e9) + 10**7, cloud)]
    types = {"/tf_static": "tf2_msgs/msg/TFMessage", POINTS: "sensor_msgs/msg/PointCloud2"}
    zero = (36.84, -2.46, 100.0)
    for k, t in enumerate(np.arange(stamp - 0.3, t_end + 0.3, 0.01)):
        x, R = pose(t)
        qx, qy, qz, qw = R.as_quat()
        ns = int(round(t * 1e9))
        if sources == "imu-orientation":
            out.append(("/imu", ns, T["sensor_msgs/msg/Imu"](
                header=header(t, "base_link"), orientation=Q(x=qx, y=qy, z=qz, w=qw),
                orientation_covariance=np.full(9, 0.01), angular_velocity=V3(x=0.0, y=0.0, z=rate),
                angular_velocity_covariance=np.zeros(9), linear_acceleration=V3(x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9))))
            continue
        out.append(("/odom", ns, T["nav_msgs/msg/Odometry"](
            header=header(t, "odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=x[2]), orientation=Q(x=qx, y=qy, z=qz, w=qw)),
                covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=rate)), covariance=np.zeros(36)))))
        if sources == "gnss+odom" and k % 10 == 0:
            lat, lon, h = pymap3d.enu2geodetic(*(x + R.apply(antenna)), *zero)  # the antenna's position
            out.append(("/fix", ns, T["sensor_msgs/msg/NavSatFix"](
                header=header(t, "gps"), status=T["sensor_msgs/msg/NavSatStatus"](status=2, service=1),
                latitude=float(lat), longitude=float(lon), altitude=float(h), position_covariance=np.zeros(9),
                position_covariance_type=0)))
    types.update({"/odom": "nav_msgs/msg/Odometry", "/fix": "sensor_msgs/msg/NavSatFix", "/imu": "sensor_msgs/msg/Imu"})
    out.sort(key=lambda m: m[1])
    bag = tmp_path / f"moving_{sources}"
    write_rosbag2(bag, ts2, out, {k: v for k, v in types.items() if any(m[0] == k for m in out)}, storage="sqlite3")

    kw = {"odom": dict(odom="/odom"), "gnss+odom": dict(odom="/odom", gnss="/fix"),
          "imu-orientation": dict(imu="/imu")}[sources]
    track, rep = read_rosbag(bag, POINTS, **kw)
    assert not rep.problems, rep.problems
    assert rep.clock == "header stamps"
    np.testing.assert_allclose(track.mount_offset, m_off, atol=1e-9)
    (t_scan, pts), = track.scans
    assert t_scan == pytest.approx(t_end, abs=1e-6)
    assert np.abs(pts - P).max() < 2e-3  # float32 points at up to 15 m, poses interpolated linearly
    raw, _ = read_rosbag(bag, POINTS, deskew_scans=False, **kw)
    assert np.abs(raw.scans[0][1] - P).max() > 0.02  # the motion matters
    # the telemetry: the pose at the scan's end (ENU around the first fix with GNSS)
    k = int(np.argmin(np.abs(track.t - t_end)))
    x_want = x_end
    if sources == "gnss+odom":
        first_fix = min(m[1] for m in out if m[0] == "/fix") * 1e-9
        x0, R0 = pose(first_fix)
        x_want = x_end - (x0 + R0.apply(antenna))  # the body, around the first fix (the antenna's position)
        lat0, lon0, h0 = pymap3d.enu2geodetic(*(x0 + R0.apply(antenna)), *zero)
        np.testing.assert_allclose(track.geo_zero, (lat0, lon0, h0), atol=1e-9)
        assert set(track.fix.tolist()) == {4}  # GBAS_FIX: RTK
    if sources != "imu-orientation":
        np.testing.assert_allclose(track.position[k], x_want, atol=1e-3)
    R_track = Rotation.from_euler("ZYX", track.attitude[k][::-1])
    assert (R_track.inv() * R_end).magnitude() < 1e-6


def test_a_recording_cut_short_lists_and_imports_what_it_holds(ouster_mcap, ouster_oracle, tmp_path, capsys):
    """The MCAP cut at 60 % of its bytes (no summary, no footer, a record cut in half): ``--list`` counts the
    messages before the cut and says where the file ends; the import keeps the first cloud, point for point."""
    from mcap.reader import make_reader

    from aerotwin.field.rosbag_import import main, read_rosbag

    cut = tmp_path / "cut.mcap"
    data = ouster_mcap.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.6)])
    # the oracle: the messages that lie wholly before the cut, by the intact file's own chunk index
    with open(ouster_mcap, "rb") as f:
        s = make_reader(f).get_summary()
    whole = [c for c in s.chunk_indexes if c.chunk_start_offset + c.chunk_length <= int(len(data) * 0.6)]
    assert main([str(cut), "--list"]) == 0
    out = capsys.readouterr().out
    assert "ends early" in out and str(cut) in out
    t_kept = max(c.message_end_time for c in whole)
    want = sum(1 for ns, _raw in raw_ros1_messages(ouster_mcap, POINTS) if ns <= t_kept)
    n_points = int(next(ln for ln in out.splitlines() if ln.split()[:1] == [POINTS]).split()[2])
    assert n_points == want == 1
    track, rep = read_rosbag(cut, POINTS, imu=IMU_TOPIC, deskew_scans=False)
    assert len(track.scans) == 1 and any("ends early" in p for p in rep.problems)
    np.testing.assert_array_equal(track.scans[0][1], ouster_oracle[0][1]["xyz"])
