"""The twin in Foxglove and ROS 2 (issue 27): the message building against Foxglove's published schemas and brute
force; a --foxglove recording, its conversion and the rosbag2 exports against a real processor's map over a real
router; the live bridge against `aerotwin up --foxglove` with Foxglove's own client library under node."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, free_port, interrupt, need_data, wait_for

from aerotwin.bus_schema import Health, MapPoints, MeshTile, Telemetry, keys
from aerotwin.core.frames import rotation_zyx
from aerotwin.formats import foxglove as fx
from aerotwin.formats import frames

pb = pytest.importorskip("foxglove_schemas_protobuf", reason="Foxglove's published protobuf schemas (test extra)")
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # noqa: E402
from foxglove_schemas_protobuf.Log_pb2 import Log  # noqa: E402
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud  # noqa: E402
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame  # noqa: E402
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402
from test_secure import certdir, secure_router  # noqa: E402,F401  (a mutual-TLS router with the access-control table)

JS = REPO / "tests" / "js"
GEO = (40.46, -79.95, 230.0)
# Foxglove's PackedElementField numeric types (foxglove/PackedElementField.proto) as numpy dtypes
NUMERIC = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}


def cloud_arrays(msg) -> dict[str, np.ndarray]:
    """A decoded foxglove.PointCloud's fields as arrays, read by its own field table (an independent decode)."""
    n = len(msg.data) // msg.point_stride
    assert n * msg.point_stride == len(msg.data)
    dt = np.dtype({"names": [f.name for f in msg.fields], "formats": [NUMERIC[f.type] for f in msg.fields],
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_stride})
    rec = np.frombuffer(msg.data, dt, count=n)
    return {name: rec[name] for name in dt.names}


def xyz(arrays) -> np.ndarray:
    return np.column_stack([arrays["x"], arrays["y"], arrays["z"]])


def rows_sorted(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float32).reshape(-1, 3)
    return p[np.lexsort((p[:, 2], p[:, 1], p[:, 0]))]


def quat_matrix(q) -> np.ndarray:
    """A unit quaternion (x, y, z, w) as a rotation matrix (the textbook formula)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ---------------------------------------------------------------- frames and messages

def test_the_quaternions_are_the_bus_rotation():
    rng = np.random.default_rng(1)
    rpy = np.column_stack([rng.uniform(-np.pi, np.pi, 500), rng.uniform(-1.5, 1.5, 500),
                           rng.uniform(-np.pi, np.pi, 500)])
    q = frames.quaternion_zyx(rpy)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    for qq, R in zip(q, rotation_zyx(rpy)):
        assert np.allclose(quat_matrix(qq), R, atol=1e-12)


def test_the_tf_tree_is_the_one_in_the_contracts_readme():
    from aerotwin.bus_schema.doc import frames_section

    readme = (REPO / "bus_schema" / "README.md").read_text()
    assert frames_section() in readme
    assert (frames.MAP, frames.drone_frame("d0"), frames.lidar_frame("d0")) == ("map", "drone/d0", "drone/d0/lidar")
    for name in ("`map`", "`drone/{drone}`", "`drone/{drone}/lidar`"):
        assert name in frames_section()


def test_a_point_cloud_decodes_with_foxgloves_published_schema():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 30, (5000, 3)).astype(np.float32)
    drone = rng.integers(0, 3, 5000).astype(np.uint16)
    colors = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    msg = PointCloud.FromString(fx.point_cloud(pts, "map", 12.25, drone, colors))
    a = cloud_arrays(msg)
    assert msg.frame_id == "map" and (msg.timestamp.seconds, msg.timestamp.nanos) == (12, 250_000_000)
    assert np.array_equal(xyz(a), pts) and np.array_equal(a["drone"], drone)
    assert np.array_equal(np.column_stack([a["red"], a["green"], a["blue"]]), colors) and (a["alpha"] == 255).all()
    assert msg.pose.orientation.w == 1.0
    # the schema the SDK advertises is Foxglove's descriptor set of the same message
    from google.protobuf import descriptor_pb2

    enc, msg_enc, data = fx.schema(fx.POINT_CLOUD)
    files = descriptor_pb2.FileDescriptorSet.FromString(data).file
    assert (enc, msg_enc) == ("protobuf", "protobuf")
    assert any(f.package == "foxglove" and any(m.name == "PointCloud" for m in f.message_type) for f in files)


def test_tiles_hold_each_point_once_in_its_square_against_brute_force():
    rng = np.random.default_rng(3)
    cloud = fx.TiledCloud(tile_size=20.0)
    sent = []
    for i in range(30):  # live increments from three drones, over negative and positive tiles
        p = rng.uniform(-70, 70, (rng.integers(1, 3000), 3)).astype(np.float32)
        d = f"d{i % 3}"
        cloud.add("f", MapPoints(t=float(i), seq=i, drone=d, points=p, sensor_origins=p, geo_zero=GEO))
        sent += [(x, d) for x in p]
    # a map/cloud chunk mixes drones: per-point ids into its own names (a new drone among them)
    p = rng.uniform(-70, 70, (4000, 3)).astype(np.float32)
    ids = rng.integers(0, 2, 4000).astype(np.uint16)
    cloud.add("f", MapPoints(t=31.0, seq=31, drone="", points=p, sensor_origins=p, geo_zero=GEO, drone_ids=ids,
                             drone_names={"0": "d1", "1": "d9"}))
    sent += [(x, ("d1", "d9")[k]) for x, k in zip(p, ids)]
    # a trajectory correction re-places d2: its earlier points go, the new ones are all of it
    p = rng.uniform(-70, 70, (2500, 3)).astype(np.float32)
    cloud.add("f", MapPoints(t=32.0, seq=32, drone="d2", points=p, sensor_origins=p, geo_zero=GEO, replace=True))
    sent = [(x, d) for x, d in sent if d != "d2"] + [(x, "d2") for x in p]

    want: dict[str, list] = {}
    for x, d in sent:  # brute force: each point's tile by its own floor division
        want.setdefault(f"{int(np.floor(x[0] / 20.0))}_{int(np.floor(x[1] / 20.0))}", []).append((x, d))
    names = cloud.drones["f"]
    got = {tile: t for (fleet, tile), t in cloud.tiles.items() if t.n}
    assert set(got) == set(want)
    for tile, rows in want.items():
        pts, dr = got[tile].arrays()
        order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
        wp = np.array([x for x, _ in rows])
        worder = np.lexsort((wp[:, 2], wp[:, 1], wp[:, 0]))
        assert np.array_equal(pts[order], wp[worder])
        assert [names[d] for _, d in (rows[k] for k in worder)] == dr[order].tolist()
    assert cloud.points == len(sent)


def test_tile_messages_packed_as_they_grow_are_the_whole_tiles():
    """Each tile's message is packed incrementally (only new points coloured and packed); after several flushes
    and a trajectory correction, every tile's newest message decodes to exactly its points with their colours."""
    rng = np.random.default_rng(5)

    def colorize(p, d):  # any function of the point and its drone: the decoded colours must be it
        return np.column_stack([(p[:, 2] * 4) % 256, d * 60, np.abs(p[:, 0]) % 256]).astype(np.uint8)

    tw = fx.FoxgloveTwin(tile_size=20.0, colorize=colorize)
    newest: dict[str, bytes] = {}
    for i in range(12):
        p = rng.uniform(-30, 30, (800, 3)).astype(np.float32)
        tw.on_message(keys.map_points("f"), MapPoints(t=float(i), seq=i, drone=f"d{i % 2}", points=p,
                                                      sensor_origins=p, geo_zero=GEO, replace=(i == 9)))
        if i % 3 == 0:  # a flush now and then: the tiles grow between their messages
            newest.update({o.topic: o.data for o in tw.tile_messages()})
    newest.update({o.topic: o.data for o in tw.tile_messages()})
    for (fleet, tile), t in tw.cloud.tiles.items():
        pts, dr = t.arrays()
        a = cloud_arrays(PointCloud.FromString(newest[fx.topic_tile(fleet, tile)]))
        assert np.array_equal(xyz(a), pts) and np.array_equal(a["drone"], dr)
        assert np.array_equal(np.column_stack([a["red"], a["green"], a["blue"]]), colorize(pts, dr))


def test_meshes_poses_and_logs_decode_with_foxglove_schemas():
    rng = np.random.default_rng(4)
    v = rng.uniform(0, 20, (300, 3)).astype(np.float32)
    tri = rng.integers(0, 300, (500, 3)).astype(np.uint32)
    mesh = MeshTile(t=5.0, seq=0, tile="0_1", vertices=v, triangles=tri, geo_zero=GEO,
                    bounds=np.array([0, 20, 20, 40.]), version=3)
    tw = fx.FoxgloveTwin()
    (out,) = tw.on_message(keys.map_mesh("f", "0_1"), mesh)
    su = SceneUpdate.FromString(out.data)
    (ent,) = su.entities
    assert out.topic == "/f/map/mesh" and ent.id == "mesh/0_1" and ent.frame_id == "map"
    (t,) = ent.triangles
    assert np.array_equal(np.array(t.indices).reshape(-1, 3), tri)
    assert np.allclose([[p.x, p.y, p.z] for p in t.points], v)

    att = np.array([[0.1, -0.2, 1.3], [0.0, 0.1, 1.4]])
    pos = np.array([[1.0, 2.0, 8.0], [1.0, 3.0, 8.0]])
    tel = Telemetry(t=7.0, seq=0, times=np.array([6.9, 7.0]), position=pos, attitude=att, velocity=np.zeros((2, 3)),
                    geo_zero=GEO)
    outs = {o.schema: o for o in tw.on_message(keys.telemetry("f", "d0"), tel)}
    (tf,) = FrameTransforms.FromString(outs[fx.FRAME_TRANSFORMS].data).transforms
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "drone/d0")
    r = tf.rotation
    assert np.allclose(quat_matrix((r.x, r.y, r.z, r.w)), rotation_zyx(att[-1]))
    assert np.allclose([tf.translation.x, tf.translation.y, tf.translation.z], pos[-1])
    poses = PosesInFrame.FromString(outs[fx.POSES_IN_FRAME].data)
    assert poses.frame_id == "map" and [p.position.y for p in poses.poses] == [2.0, 3.0]  # 1 m apart >= 0.5 m step

    def beat(seq, rejected, err=""):
        return Health(t=100.0 + seq, seq=seq, service="processor", instance="0", received=10, published=5,
                      rejected=rejected, queue_depth=0, uptime_s=3.0, last_error=err)

    first = [Log.FromString(o.data) for o in tw.on_message(keys.health("processor", "0"), beat(0, 0))]
    same = tw.on_message(keys.health("processor", "0"), beat(1, 0))
    worse = [Log.FromString(o.data) for o in tw.on_message(keys.health("processor", "0"), beat(2, 2, "bad scan"))]
    assert [m.level for m in first] == [Log.INFO] and not same
    assert [m.level for m in worse] == [Log.WARNING] and "bad scan" in worse[0].message
    assert worse[0].name == "processor/0"
    assert not tw.silent(now=102.0 + fx.SILENT_S)  # its newest beat (t = 102) is not yet too old
    (quiet,) = [Log.FromString(o.data) for o in tw.silent(now=102.5 + fx.SILENT_S)]
    assert quiet.level == Log.WARNING and "no heartbeat" in quiet.message and not tw.silent(now=200.0)  # once
    back = [Log.FromString(o.data) for o in tw.on_message(keys.health("processor", "0"), beat(3, 2))]
    assert [m.level for m in back] == [Log.INFO] and "again" in back[0].message




def test_a_mesh_tile_as_a_glb_model_lands_where_its_triangles_do():
    """--mesh-as both: the SceneUpdate carries the tile's GLB as a model primitive beside the triangle list. Read with
    trimesh (an independent glTF reader, node transforms applied) and turned as Foxglove's 3D panel turns a glTF
    model (rotateX(+90°): glTF's Y-up to its Z-up, its ModelCache), the model's triangles are the tile's in `map`."""
    import io

    import trimesh

    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(9.0), indexing="ij"), -1).reshape(-1, 2)
    rng = np.random.default_rng(8)
    v = np.column_stack([g * 1.7 + [120.0, -40.0], 30 + rng.normal(0, 0.5, len(g))]).astype(np.float32)
    tri = np.array([[i * 9 + j, (i + 1) * 9 + j, i * 9 + j + 1] for i in range(11) for j in range(8)] +
                   [[(i + 1) * 9 + j, (i + 1) * 9 + j + 1, i * 9 + j + 1] for i in range(11) for j in range(8)],
                   np.uint32)
    mesh = MeshTile(t=5.0, seq=0, tile="6_-2", vertices=v, triangles=tri, geo_zero=GEO,
                    bounds=np.array([120, -40, 140, -20.]), version=2)
    (ent,) = SceneUpdate.FromString(fx.scene_update(mesh, mesh_as="both")).entities
    (model,) = ent.models
    assert ent.frame_id == "map" and model.media_type == "model/gltf-binary" and len(ent.triangles) == 1
    scene = trimesh.load(io.BytesIO(model.data), file_type="glb", process=False, force="scene")
    got = np.concatenate([m.vertices[m.faces] for m in scene.dump()])  # (F, 3 corners, 3), glTF world
    rx = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # three.js rotateX(+pi/2)
    got = got @ rx.T
    want = v.astype(np.float64)[tri]

    def key(corners):  # a triangle as its corners, rounded to 1 mm, rotation-invariant order
        return tuple(sorted(tuple(np.round(c, 3)) for c in corners))
    assert sorted(map(key, got)) == sorted(map(key, want))
    (only,) = SceneUpdate.FromString(fx.scene_update(mesh, mesh_as="model")).entities
    assert len(only.models) == 1 and not only.triangles

def test_two_fleets_get_a_tree_each():
    """A twin serving several fleets names every frame '{fleet}/...': the same drone name in two fleets is two
    frames under two roots, and each fleet's tiles, meshes and paths are in its own map."""
    tw = fx.FoxgloveTwin(tile_size=20.0, fleet_frames=True)
    rng = np.random.default_rng(6)
    seen = {}
    for fleet, z in (("a", 10.0), ("b", 20.0)):
        p = rng.uniform(0, 15, (100, 3)).astype(np.float32)
        tw.on_message(keys.map_points(fleet), MapPoints(t=1.0, seq=0, drone="d0", points=p, sensor_origins=p,
                                                        geo_zero=GEO))
        tel = Telemetry(t=2.0, seq=0, times=np.array([2.0]), position=np.array([[1.0, 2.0, z]]),
                        attitude=np.zeros((1, 3)), velocity=np.zeros((1, 3)), geo_zero=GEO)
        outs = {o.schema: o for o in tw.on_message(keys.telemetry(fleet, "d0"), tel)}
        (tf,) = FrameTransforms.FromString(outs[fx.FRAME_TRANSFORMS].data).transforms
        seen[tf.child_frame_id] = (tf.parent_frame_id, tf.translation.z)
        assert PosesInFrame.FromString(outs[fx.POSES_IN_FRAME].data).frame_id == f"{fleet}/map"
        mesh = MeshTile(t=3.0, seq=0, tile="0_0", vertices=p[:3], triangles=np.array([[0, 1, 2]], np.uint32),
                        geo_zero=GEO, bounds=np.array([0, 0, 20, 20.]), version=1)
        (out,) = tw.on_message(keys.map_mesh(fleet, "0_0"), mesh)
        assert SceneUpdate.FromString(out.data).entities[0].frame_id == f"{fleet}/map"
    assert seen == {"a/drone/d0": ("a/map", 10.0), "b/drone/d0": ("b/map", 20.0)}
    clouds = {o.topic: PointCloud.FromString(o.data).frame_id for o in tw.tile_messages()}
    assert clouds == {fx.topic_tile("a", "0_0"): "a/map", fx.topic_tile("b", "0_0"): "b/map"}
    one = fx.FoxgloveTwin()  # one fleet: the contract's names as they are
    (o, *_) = one.on_message(keys.telemetry("a", "d0"), tel)
    assert FrameTransforms.FromString(o.data).transforms[0].child_frame_id == "drone/d0"

def test_trainer_metrics_are_json_their_schema_accepts():
    import jsonschema

    from aerotwin.bus_schema import TrainerMetrics

    m = TrainerMetrics(t=3.5, seq=0, global_step=1200, episodes=4, epsilon=0.3, steps_per_s=110.0, loss=0.02,
                       values={"charts/episodic_length": 150, "note": "text", "bad": float("nan")})
    (out,) = fx.FoxgloveTwin().on_message(keys.trainer_metrics("f"), m)
    doc = json.loads(out.data)
    enc, msg_enc, schema = fx.schema(out.schema)
    assert (out.topic, enc, msg_enc) == ("/f/trainer/metrics", "jsonschema", "json")
    jsonschema.validate(doc, json.loads(schema))
    assert doc["global_step"] == 1200 and doc["loss"] == 0.02 and "episode_reward" not in doc
    assert doc["values"] == {"charts_episodic_length": 150}  # plottable numbers only; '/' would split a path


def test_a_bag_latches_the_map_and_every_static_transform(tmp_path):
    """Read back by rosbags: /tf_static's newest message carries every static transform so far (a late subscriber
    of `ros2 bag play` gets them all), offered transient local like the whole map's topic."""
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability

    from aerotwin.formats.rosbag2 import Rosbag2Twin

    with Rosbag2Twin(tmp_path / "bag") as bag:
        for d, z in (("d0", 0.1), ("d1", 0.2), ("d0", 0.3)):  # d0's second mount is no news: one static per pair
            bag.transform(1.0, frames.drone_frame(d), frames.lidar_frame(d), (0, 0, z), (0, 0, 0), static=True)
        bag.map_cloud(2.0, "f", np.ones((7, 3), np.float32))
    with AnyReader([tmp_path / "bag"]) as r:
        by = {c.topic: c for c in r.connections}
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=[by["/tf_static"]])]
        qos = {t: c.ext.offered_qos_profiles[0].durability for t, c in by.items()}
    assert [[(x.child_frame_id, x.transform.translation.z) for x in m.transforms] for m in msgs] == [
        [("drone/d0/lidar", 0.1)], [("drone/d0/lidar", 0.1), ("drone/d1/lidar", 0.2)]]
    assert qos == {"/tf_static": QosDurability.TRANSIENT_LOCAL, "/f/map": QosDurability.TRANSIENT_LOCAL}


# ---------------------------------------------------------------- recordings and bags from a real processor

PROC_FLAGS = ["--store", "", "--c-range", "40"]


def _cloud(session, fleet) -> np.ndarray:
    from aerotwin.common.bus import query_all

    chunks = [MapPoints.decode(p) for p in query_all(session, keys.map_cloud(fleet), timeout=10)]
    return np.concatenate([np.asarray(c.points) for c in chunks] or [np.zeros((0, 3), np.float32)])


def _tiles_of(path: Path) -> tuple[np.ndarray, dict[str, int]]:
    """The newest message of each map tile topic in a recording, decoded with Foxglove's published schema."""
    from mcap.reader import make_reader

    newest: dict[str, bytes] = {}
    schemas: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "msgpack":
                continue
            schemas[schema.name] = schemas.get(schema.name, 0) + 1
            if "/map/tiles/" in channel.topic:
                assert schema.name == "foxglove.PointCloud" and schema.encoding == "protobuf"
                newest[channel.topic] = msg.data
    parts = [xyz(cloud_arrays(PointCloud.FromString(d))) for d in newest.values()]
    return np.concatenate(parts or [np.zeros((0, 3), np.float32)]), schemas


def _bag_clouds(path: Path, topic: str) -> list[np.ndarray]:
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([path]) as r:
        for conn, _t, raw in r.messages(connections=[c for c in r.connections if c.topic == topic]):
            m = r.deserialize(raw, conn.msgtype)
            assert conn.msgtype == "sensor_msgs/msg/PointCloud2" and m.header.frame_id == "map"
            f = {x.name: x for x in m.fields}
            assert all(f[n].datatype == 7 for n in "xyz") and not m.is_bigendian
            dt = np.dtype({"names": list("xyz"), "formats": ["<f4"] * 3, "offsets": [f[n].offset for n in "xyz"],
                           "itemsize": m.point_step})
            rec = np.frombuffer(np.asarray(m.data, np.uint8).tobytes(), dt, count=m.width * m.height)
            out.append(np.column_stack([rec["x"], rec["y"], rec["z"]]))
    return out


def test_a_foxglove_recording_and_the_bags_hold_the_processors_map(zenoh_router, proc_guard, tmp_path):
    """A real av2 LiDAR log replayed into a real processor; `aerotwin record --foxglove` beside it. Oracle: the
    processor's own map (map/cloud). The recording's newest PointCloud per tile, decoded with Foxglove's published
    schema, is that map, point for point; so is `aerotwin convert --foxglove`'s, and the PointCloud2 of both
    rosbag2 routes (`aerotwin export --format rosbag2`, `aerotwin convert --rosbag2`), read back by rosbags."""
    from aerotwin.field.importers import read_av2, write_track
    from aerotwin.field.mcap_io import ReplayConfig, replay
    from aerotwin.common.runtime import Node

    track = read_av2(need_data("a_lidar_gnss_sequence", "av2_log_7fab2350"))
    src = tmp_path / "av2.mcap"
    n_tel, n_scan = write_track(track, src, "av", "car")
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin.processor", "--fleet", "av", *PROC_FLAGS,
                                        *bus_argv(zenoh_router), "--log-level", "WARNING"], cwd=REPO))
    out = tmp_path / "fox.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "aerotwin", "record", str(out), "--foxglove",
                            "--keys", keys.map_points("av"), "--keys", keys.telemetry("av"), "--keys", keys.scan("av"),
                            *bus_argv(zenoh_router), "--instance", "fx"], cwd=REPO)
    proc_guard.append(rec)
    with client_session(zenoh_router) as s:
        beats = set()
        sub = s.declare_subscriber(keys.health("*", "*"), lambda smp: beats.add(keys.parse_health_key(
            str(smp.key_expr))[0]))
        wait_for(lambda: {"record", "processor"} <= beats, timeout=60, what=lambda: f"heartbeats (seen {beats})")
        wait_for(lambda: _try(lambda: _cloud(s, "av")) is not None, timeout=60, what="the processor's map/cloud")
        cfg = ReplayConfig.from_args([str(src), *bus_argv(zenoh_router), "--speed", "0"])
        with Node("replay", cfg, install_signals=False) as node:
            time.sleep(0.3)
            sent = replay(cfg, node)
        assert sent == n_tel + n_scan
        sizes = []  # the map is done when two answers a second apart agree (two scans: seconds at most)

        def settled():
            sizes.append(len(_cloud(s, "av")))
            time.sleep(1.0)
            return len(sizes) > 2 and sizes[-1] == sizes[-2] == sizes[-3] > 0
        wait_for(settled, timeout=60, what=lambda: f"the map to settle (sizes {sizes[-5:]})")
        the_map = _cloud(s, "av")
        late = _late_joiner(zenoh_router, proc_guard, "av", len(the_map))
        bag_export = tmp_path / "export_bag"
        r = subprocess.run([sys.executable, "-m", "aerotwin", "export", "--fleet", "av", "--store", "", str(bag_export),
                            "--format", "rosbag2", *bus_argv(zenoh_router)], cwd=REPO, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        sub.undeclare()
    interrupt(rec, 30.0, signal.SIGTERM)  # the recorder writes every tile's newest cloud, then closes the file
    assert rec.returncode == 0

    want = rows_sorted(the_map)
    assert len(want) > 10_000  # two real sweeps, 40 m around the car
    if late is not None:  # a bridge started after the map was made serves all of it, each point once
        assert late["why"] == "done" and late["points"] == len(want) and late["decode_errors"] == 0, late
    got, schemas = _tiles_of(out)
    assert np.array_equal(rows_sorted(got), want)
    assert {"foxglove.PointCloud", "foxglove.FrameTransforms", "foxglove.PosesInFrame"} <= set(schemas)
    # the recording's msgpack side is the bus as it was: its map points are the map too
    from aerotwin.field.mcap_io import read_recording

    inc = [MapPoints.decode(p).points for k, _, p in read_recording(out) if k == keys.map_points("av")]
    assert np.array_equal(rows_sorted(np.concatenate(inc)), want)

    converted = tmp_path / "converted.mcap"
    r = subprocess.run([sys.executable, "-m", "aerotwin", "convert", str(out), str(converted), "--foxglove"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert np.array_equal(rows_sorted(_tiles_of(converted)[0]), want)

    (exported,) = _bag_clouds(bag_export, "/av/map")
    assert np.array_equal(rows_sorted(exported), want)
    bag = tmp_path / "converted_bag"
    r = subprocess.run([sys.executable, "-m", "aerotwin", "convert", str(out), str(bag), "--rosbag2"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    (whole,) = _bag_clouds(bag, "/av/map")
    assert np.array_equal(rows_sorted(whole), want)
    assert np.array_equal(rows_sorted(np.concatenate(_bag_clouds(bag, "/av/map/points"))), want)
    _check_bag_frames(bag, track)


def _late_joiner(endpoint: str, proc_guard, fleet: str, n_points: int) -> dict | None:
    """A bridge started now (the map already made) and Foxglove's client: its summary (None without node)."""
    if _node_client_ready():
        return None
    port = free_port()
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin.viewer.foxglove", *bus_argv(endpoint),
                                        "--fleet", fleet, "--port", str(port), "--host", "127.0.0.1", "--no-scans"],
                                       cwd=REPO))
    wait_for(lambda: _listening(port), timeout=60, what="the late bridge's WebSocket port")
    r = subprocess.run(["node", str(JS / "foxglove_client.mjs"), f"ws://127.0.0.1:{port}", "--timeout-s", "60",
                        "--min-points", str(n_points), "--min-triangles", "0"],
                       cwd=JS, capture_output=True, text=True, timeout=120)
    lines = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, r.stderr[-2000:]
    return lines[-1]


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _check_bag_frames(bag: Path, track) -> None:
    """/tf carries map -> drone/car at each telemetry block's newest pose; /tf_static the LiDAR mount once; the
    path is in map. Oracle: the recorded poses (the importer's track) through the core's rotation."""
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        by = {c.topic: c for c in r.connections}
        assert by["/tf"].msgtype == "tf2_msgs/msg/TFMessage" and by["/av/drone/car/path"].msgtype == "nav_msgs/msg/Path"
        tfs = [r.deserialize(raw, c.msgtype).transforms[0] for c, _, raw in r.messages(connections=[by["/tf"]])]
        static = [r.deserialize(raw, c.msgtype).transforms[0]
                  for c, _, raw in r.messages(connections=[by["/tf_static"]])]
    assert {(t.header.frame_id, t.child_frame_id) for t in tfs} == {("map", "drone/car")}
    assert [(t.header.frame_id, t.child_frame_id) for t in static] == [("drone/car", "drone/car/lidar")]
    last = tfs[-1]
    q = last.transform.rotation
    assert np.allclose(quat_matrix((q.x, q.y, q.z, q.w)), rotation_zyx(track.attitude[-1]), atol=1e-9)
    assert np.allclose([last.transform.translation.x, last.transform.translation.y], track.position[-1][:2], atol=1e-6)


def _try(fn):
    try:
        return fn()
    except Exception:  # not answering yet
        return None


# ---------------------------------------------------------------- the live bridge, with Foxglove's own client

def _node_client_ready() -> str:
    if shutil.which("node") is None:
        return "node is not installed"
    if not (JS / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        return "tests/js has no node_modules (npm ci --prefix tests/js)"
    return ""


def test_foxglove_client_sees_the_twin_of_aerotwin_up(tmp_path):
    """`aerotwin up --foxglove` (2 drones, the demo's defaults) and @foxglove/ws-protocol's FoxgloveClient under node:
    the advertised channels carry Foxglove's schema names; within 90 s it decodes >= 100,000 map points from the
    PointCloud tiles (each by its own field table, all finite), a SceneUpdate with triangles (recon's meshes) and a
    FrameTransform map -> drone/{d} for each drone. The points it holds are at most the processor's map (no tile
    counted twice)."""
    why = _node_client_ready()
    if why:
        pytest.skip(why)
    router, http, fox = f"tcp/127.0.0.1:{free_port()}", free_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    up = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--duration", "240", "--no-browser", "--no-restart",
                           "--drones", "2", "--port", str(http), "--router", router, "--state-dir", str(tmp_path),
                           "--foxglove", str(fox)], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        def listening():
            assert up.poll() is None, f"aerotwin up exited {up.returncode}: {_tail(tmp_path)}"
            return _listening(fox)
        wait_for(listening, timeout=60, what="the bridge's WebSocket port")
        client = subprocess.run(["node", str(JS / "foxglove_client.mjs"), f"ws://127.0.0.1:{fox}", "--timeout-s", "90",
                                 "--min-points", "100000", "--drones", "d0,d1"], cwd=JS, capture_output=True,
                                text=True, timeout=150)
        lines = [json.loads(ln) for ln in client.stdout.splitlines() if ln.startswith("{")]
        assert lines, client.stderr[-2000:]
        summary = lines[-1]
        with client_session(router) as s:
            map_size = len(_cloud(s, keys.DEFAULT_FLEET))
    finally:
        interrupt(up, 30.0)
    channels = {c["topic"]: c["schemaName"] for ln in lines if "channels" in ln for c in ln["channels"]}
    fleet = keys.DEFAULT_FLEET
    assert channels[f"/{fleet}/tf"] == "foxglove.FrameTransforms"
    assert channels[f"/{fleet}/map/mesh"] == "foxglove.SceneUpdate"
    assert channels["/health"] == "foxglove.Log"
    assert channels[f"/{fleet}/drone/d0/trajectory"] == "foxglove.PosesInFrame"
    assert channels[f"/{fleet}/drone/d0/scan"] == "foxglove.PointCloud"
    tiles = [t for t in channels if t.startswith(f"/{fleet}/map/tiles/")]
    assert tiles and all(channels[t] == "foxglove.PointCloud" for t in tiles)
    assert summary["why"] == "done", summary
    assert summary["decode_errors"] == 0, summary["first_error"]
    assert summary["points"] >= 100_000 and summary["all_finite"]
    assert summary["points"] <= map_size, (summary["points"], map_size)
    assert summary["triangles"] > 0
    assert summary["frames"]["drone/d0"] == summary["frames"]["drone/d1"] == "map"
    assert summary["frames"].get("drone/d0/lidar") == "drone/d0"
    assert summary["fields"][:3] == ["x", "y", "z"]
    assert {"red", "green", "blue", "alpha", "drone"} <= set(summary["fields"])


def _tail(state: Path) -> str:
    log = state / "logs" / "foxglove.log"
    return log.read_text()[-2000:] if log.exists() else "(no foxglove.log)"


def test_a_busy_port_is_one_clear_line_and_exit_2():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "aerotwin", "foxglove", "--no-multicast-scouting", "--host",
                            "127.0.0.1", "--port", str(port)], cwd=REPO, capture_output=True, text=True, timeout=60)
    errors = [ln for ln in (r.stdout + r.stderr).splitlines() if " ERROR " in ln]
    assert r.returncode == 2 and len(errors) == 1 and f"127.0.0.1:{port}" in errors[0], r.stderr[-1500:]


# ---------------------------------------------------------------- the bridge on the secure bus

def test_the_bridge_receives_the_map_on_a_secure_bus_as_its_own_identity(secure_router, certdir):
    """`aerotwin foxglove --certs DIR` on a mutual-TLS router with the access-control table: it connects as the
    `foxglove` identity (its default), asks the processor's map/cloud, is delivered map/points and a drone's telemetry,
    and its heartbeat (its own row's only put) says it holds every point: the answer's and the live increment's."""
    endpoint, client = secure_router
    processor, drone, router = client("processor"), client("drone-d0"), client("router")
    rng = np.random.default_rng(11)
    old = rng.uniform(-40, 40, (4000, 3)).astype(np.float32)
    new = rng.uniform(-40, 40, (1500, 3)).astype(np.float32)
    answer = MapPoints(t=1.0, seq=0, drone="d0", points=old, sensor_origins=old, geo_zero=GEO).encode()
    queryable = processor.declare_queryable(keys.map_cloud("city"), lambda q: q.reply(keys.map_cloud("city"), answer))
    beats: list = []
    router.declare_subscriber(keys.health("foxglove", "*"), lambda s: beats.append(Health.decode(s.payload.to_bytes())))
    bridge = subprocess.Popen([sys.executable, "-m", "aerotwin", "foxglove", "--mode", "client", "--connect", endpoint,
                               "--no-multicast-scouting", "--certs", str(certdir), "--fleet", "city", "--host",
                               "127.0.0.1", "--port", str(free_port()), "--instance", "sec"], cwd=REPO)
    try:
        wait_for(lambda: beats and beats[-1].values.get("points") == len(old), timeout=60,
                 what=lambda: f"the bridge's heartbeat holding the map/cloud answer ({beats[-1:]})")
        pub = processor.declare_publisher(keys.map_points("city"))
        wait_for(lambda: pub.matching_status.matching, timeout=30, what="the bridge's map/points subscription")
        pub.put(MapPoints(t=2.0, seq=1, drone="d0", points=new, sensor_origins=new, geo_zero=GEO).encode())
        tel = Telemetry(t=2.0, seq=0, times=np.array([2.0]), position=np.array([[1.0, 2.0, 30.0]]),
                        attitude=np.zeros((1, 3)), velocity=np.zeros((1, 3)), geo_zero=GEO)
        drone.put(keys.telemetry("city", "d0"), tel.encode())
        wait_for(lambda: beats[-1].values.get("points") == len(old) + len(new), timeout=30,
                 what=lambda: f"the live increment in the bridge's map ({beats[-1].values})")
        assert beats[-1].rejected == 0
    finally:
        interrupt(bridge, 20.0, signal.SIGTERM)
        queryable.undeclare()
