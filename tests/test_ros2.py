"""The twin as live ROS 2 topics over rmw_zenoh (issue 27 item 3), checked without a ROS 2 installation.

Oracles: rmw_zenoh's own published examples (a talker's and a static_transform_publisher's liveliness tokens, the
RIHS01 hashes ROS 2 Jazzy generates for the three types), rmw_zenoh's token parsing rules (``Entity::make``,
``keyexpr_to_qos`` in liveliness_utils.cpp, re-implemented here independently of the code under test), zenoh's own
deserializer for the attachment, rosbags' CDR deserializer for the payloads, a real processor's map (map/cloud) and
the recorded poses. A test session subscribes the way an rmw_zenoh subscription does: a plain subscriber on a
volatile topic's data key, a zenoh AdvancedSubscriber with late-publisher detection on a transient-local one.
What no test here shows: a real ``rclcpp`` node on rmw_zenoh receiving them (no ROS 2 here; docs/formats.md).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, need_data, wait_for

from aerotwin.bus_schema import MapPoints, Telemetry, keys
from aerotwin.core.frames import rotation_zyx
from aerotwin.formats import rmw_zenoh as rz

pytest.importorskip("rosbags", reason="rosbags (the field/processor extra) writes and reads the CDR")
zenoh = pytest.importorskip("zenoh")
import zenoh.ext as zx  # noqa: E402

from test_foxglove import PROC_FLAGS, _cloud, quat_matrix, rows_sorted  # noqa: E402

# Published by ROS 2 Jazzy's rosidl (REP 2011), as other rmw_zenoh clients pin them
HASH = {"std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
        "sensor_msgs/msg/PointCloud2": "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
        "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
        "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"}
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"
# rmw_zenoh's tokens as a real talker (demo_nodes_cpp, depth 7) and static_transform_publisher declare them
TALKER = (f"@ros2_lv/0/{ZID}/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{HASH['std_msgs/msg/String']}"
          "/::,7:,:,:,,")
STATIC = (f"@ros2_lv/0/{ZID}/0/11/MP/%/%/static_transform_publisher/%tf_static/tf2_msgs::msg::dds_::TFMessage_/"
          f"{HASH['tf2_msgs/msg/TFMessage']}/:1:,1:,:,:,,")
TYPES = {"/tf": "tf2_msgs/msg/TFMessage", "/tf_static": "tf2_msgs/msg/TFMessage"}


def parse_token(token: str) -> dict | None:
    """An rmw_zenoh liveliness token as its graph cache reads it (Entity::make), or None where it refuses one."""
    parts = token.split("/")
    if len(parts) < 9 or any(not p for p in parts) or parts[0] != "@ros2_lv":
        return None
    kind = parts[5]
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        return None
    out = {"domain": int(parts[1]), "zid": parts[2], "nid": parts[3], "id": parts[4], "kind": kind,
           "enclave": parts[6].replace("%", "/"), "namespace": parts[7].replace("%", "/"),
           "node": parts[8].replace("%", "/")}
    if kind == "NN":
        return out
    if len(parts) < 13:
        return None
    qos = parts[12].split(":")
    if len(qos) < 6:
        return None
    hist, dl, ls, lv = (qos[2].split(","), qos[3].split(","), qos[4].split(","), qos[5].split(","))
    if len(hist) < 2 or len(dl) < 2 or len(ls) < 2 or len(lv) < 3:
        return None
    for v in [qos[0], qos[1], *hist, *dl, *ls, *lv]:
        if v and not v.isdigit():
            return None
    out.update(topic=parts[9].replace("%", "/"), type=parts[10].replace("%", "/"), hash=parts[11],
               reliability=int(qos[0] or 1), durability=int(qos[1] or 2), history=int(hist[0] or 1),
               depth=int(hist[1] or 10))
    return out


def ros_type(dds: str) -> str:
    """'sensor_msgs::msg::dds_::PointCloud2_' → 'sensor_msgs/msg/PointCloud2'."""
    pkg, kind, _dds, name = dds.split("::")
    return f"{pkg}/{kind}/{name[:-1]}"


def data_key(topic: str, msgtype: str, domain: int = 0) -> str:
    pkg, kind, name = msgtype.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::{kind}::dds_::{name}_/{HASH[msgtype]}"


def cloud_xyz(msg) -> np.ndarray:
    f = {x.name: x for x in msg.fields}
    assert all(f[n].datatype == 7 for n in "xyz") and not msg.is_bigendian  # FLOAT32, little-endian
    dt = np.dtype({"names": list("xyz"), "formats": ["<f4"] * 3, "offsets": [f[n].offset for n in "xyz"],
                   "itemsize": msg.point_step})
    rec = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dt, count=msg.width * msg.height)
    return np.column_stack([rec["x"], rec["y"], rec["z"]])


# ---------------------------------------------------------------- the conventions, against rmw_zenoh's examples

def test_names_tokens_and_hashes_are_rmw_zenohs():
    from aerotwin.formats.rosbag2 import RosMessages

    m = RosMessages()
    for msgtype, h in HASH.items():
        assert m.type_hash(msgtype) == h, msgtype
    assert rz.endpoint_token(0, ZID, 0, 11, rz.PUBLISHER, "/", "talker", "/chatter", "std_msgs/msg/String",
                             HASH["std_msgs/msg/String"], rz.Qos(depth=7)) == TALKER
    assert rz.endpoint_token(0, ZID, 0, 11, rz.PUBLISHER, "/", "static_transform_publisher", "/tf_static",
                             "tf2_msgs/msg/TFMessage", HASH["tf2_msgs/msg/TFMessage"], rz.LATCHED) == STATIC
    assert rz.data_key(0, "/city/map", "sensor_msgs/msg/PointCloud2", HASH["sensor_msgs/msg/PointCloud2"]) == \
        data_key("/city/map", "sensor_msgs/msg/PointCloud2")
    node = parse_token(rz.node_token(3, ZID, 0, "/", "aerotwin"))
    assert node == {"domain": 3, "zid": ZID, "nid": "0", "id": "0", "kind": "NN", "enclave": "/", "namespace": "/",
                    "node": "aerotwin"}
    for q in (rz.DEFAULT_QOS, rz.LATCHED, rz.TF, rz.Qos(rz.BEST_EFFORT, rz.VOLATILE, rz.KEEP_ALL, 1)):
        p = parse_token(rz.endpoint_token(0, ZID, 0, 4, rz.PUBLISHER, "/", "n", "/a/b", "nav_msgs/msg/Path",
                                          HASH["nav_msgs/msg/Path"], q))
        assert (p["topic"], p["type"], p["reliability"], p["durability"], p["history"], p["depth"]) == (
            "/a/b", "nav_msgs::msg::dds_::Path_", q.reliability, q.durability, q.history, q.depth)
    assert [rz.ros_name(s) for s in ("d0", "city-1", "7", "a.b")] == ["d0", "city_1", "_7", "a_b"]
    for bad in ("city/map", "/a//b", "/a/*", "/1a"):
        with pytest.raises(ValueError):
            rz.check_topic(bad)


def test_the_attachment_is_zenohs_serialization_of_seq_time_gid():
    gid = rz.gid(TALKER)
    att = rz.attachment(42, 1_700_000_000_123_456_789, gid)
    seq, t, g = zx.z_deserialize(tuple[zx.Int64, zx.Int64, bytes], zenoh.ZBytes(att))
    assert (int(seq), int(t), g) == (42, 1_700_000_000_123_456_789, gid) and len(gid) == 16
    assert att == zx.z_serialize((zx.Int64(42), zx.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert rz.gid(STATIC) != gid


# ---------------------------------------------------------------- live: a real processor's map, as a ROS node sees it

class RosSide:
    """A test session subscribing as rmw_zenoh subscriptions do; each sample kept with its attachment."""

    def __init__(self, endpoint: str):
        from aerotwin.formats.rosbag2 import RosMessages

        self.s = client_session(endpoint)
        self.ts = RosMessages().ts
        self.samples: dict[str, list[tuple[bytes, bytes | None]]] = {}
        self.lock = threading.Lock()
        self.subs = []

    def _keep(self, topic: str):
        def cb(sample):
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            with self.lock:
                self.samples.setdefault(topic, []).append((sample.payload.to_bytes(), att))
        return cb

    def volatile(self, topic: str, msgtype: str) -> None:
        self.subs.append(self.s.declare_subscriber(data_key(topic, msgtype), self._keep(topic)))

    def transient_local(self, topic: str, msgtype: str) -> None:
        self.subs.append(zx.declare_advanced_subscriber(
            self.s, data_key(topic, msgtype), self._keep(topic),
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=zx.RecoveryConfig(periodic_queries=None, heartbeat=True), subscriber_detection=True))

    def messages(self, topic: str, msgtype: str) -> list:
        with self.lock:
            raw = list(self.samples.get(topic, []))
        return [self.ts.deserialize_cdr(p, msgtype) for p, _ in raw]

    def attachments(self, topic: str) -> list[tuple[int, int, bytes]]:
        with self.lock:
            raw = list(self.samples.get(topic, []))
        out = []
        for _, a in raw:
            assert a is not None, f"a sample on {topic} without the attachment rmw_zenoh requires"
            seq, t, g = zx.z_deserialize(tuple[zx.Int64, zx.Int64, bytes], zenoh.ZBytes(a))
            out.append((int(seq), int(t), g))
        return out

    def tokens(self) -> list[dict]:
        replies = self.s.liveliness().get("@ros2_lv/0/**", timeout=5.0)
        keys_ = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        parsed = [parse_token(k) for k in keys_]
        assert all(p is not None for p in parsed), [k for k, p in zip(keys_, parsed) if p is None]
        return parsed

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.s.close()


def test_a_ros_node_sees_the_processors_map_and_the_poses(zenoh_router, proc_guard, tmp_path):
    """A real av2 LiDAR log replayed into a real processor; `aerotwin foxglove --ros2 --no-websocket` beside it. As
    a ROS 2 node on rmw_zenoh would: the liveliness tokens parse by rmw_zenoh's rules and name each topic with its
    type, RIHS01 hash and QoS; a late transient-local subscription to /av/map gets the whole map from the publisher's
    cache, and its PointCloud2 (rosbags' CDR decode) is the processor's map/cloud point for point; /tf carries
    map -> drone/car at the recorded pose, /tf_static the LiDAR mount; every sample has the attachment, its
    sequence numbers increasing, one GID per publisher."""
    from aerotwin.field.importers import read_av2, write_track
    from aerotwin.field.mcap_io import ReplayConfig, replay
    from aerotwin.common.runtime import Node

    track = read_av2(need_data("a_lidar_gnss_sequence", "av2_log_7fab2350"))
    src = tmp_path / "av2.mcap"
    n_tel, n_scan = write_track(track, src, "av", "car")
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin.processor", "--fleet", "av", *PROC_FLAGS,
                                        *bus_argv(zenoh_router), "--log-level", "WARNING"], cwd=REPO))
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin", "foxglove", "--ros2", "--no-websocket",
                                        "--fleet", "av", "--ros-map-period", "1", *bus_argv(zenoh_router),
                                        "--instance", "ros"], cwd=REPO))
    ros = RosSide(zenoh_router)
    try:
        ros.volatile("/tf", TYPES["/tf"])
        ros.volatile("/av/drone/car/path", "nav_msgs/msg/Path")
        beats = set()
        sub = ros.s.declare_subscriber(keys.health("*", "*"), lambda smp: beats.add(keys.parse_health_key(
            str(smp.key_expr))[0]))
        wait_for(lambda: {"foxglove", "processor"} <= beats, timeout=60, what=lambda: f"heartbeats (seen {beats})")
        wait_for(lambda: any(t["kind"] == "NN" and t["node"] == "aerotwin" for t in ros.tokens()), timeout=30,
                 what="the bridge's ROS node token")
        cfg = ReplayConfig.from_args([str(src), *bus_argv(zenoh_router), "--speed", "0"])
        with Node("replay", cfg, install_signals=False) as node:
            time.sleep(0.3)
            sent = replay(cfg, node)
        assert sent == n_tel + n_scan
        sizes = []

        def settled():
            sizes.append(len(_cloud(ros.s, "av")))
            time.sleep(1.0)
            return len(sizes) > 2 and sizes[-1] == sizes[-2] == sizes[-3] > 0
        wait_for(settled, timeout=60, what=lambda: f"the map to settle (sizes {sizes[-5:]})")
        the_map = _cloud(ros.s, "av")
        # late joiners, as a ROS node started now: transient local gets the publisher's cached newest message
        ros.transient_local("/av/map", "sensor_msgs/msg/PointCloud2")
        ros.transient_local("/tf_static", TYPES["/tf_static"])

        def whole():
            ms = ros.messages("/av/map", "sensor_msgs/msg/PointCloud2")
            return ms and ms[-1].width == len(the_map)
        wait_for(whole, timeout=30, what=lambda: f"a whole map of {len(the_map)} points on /av/map (got "
                                                 f"{[m.width for m in ros.messages('/av/map', 'sensor_msgs/msg/PointCloud2')]})")
        wait_for(lambda: ros.messages("/tf_static", TYPES["/tf_static"]), timeout=30, what="/tf_static")
        tokens = ros.tokens()
        sub.undeclare()

        assert len(the_map) > 10_000
        cloud = ros.messages("/av/map", "sensor_msgs/msg/PointCloud2")[-1]
        assert cloud.header.frame_id == "map"
        assert np.array_equal(rows_sorted(cloud_xyz(cloud)), rows_sorted(the_map))

        tfs = [m.transforms for m in ros.messages("/tf", TYPES["/tf"])]
        assert tfs and all(len(t) == 1 for t in tfs)
        assert {(t[0].header.frame_id, t[0].child_frame_id) for t in tfs} == {("map", "drone/car")}
        last = tfs[-1][0]
        q = last.transform.rotation
        assert np.allclose(quat_matrix((q.x, q.y, q.z, q.w)), rotation_zyx(track.attitude[-1]), atol=1e-9)
        tr = last.transform.translation
        assert np.allclose([tr.x, tr.y, tr.z], track.position[-1], atol=1e-6)
        (static,) = ros.messages("/tf_static", TYPES["/tf_static"])[-1:]
        (mount,) = static.transforms
        assert (mount.header.frame_id, mount.child_frame_id) == ("drone/car", "drone/car/lidar")
        paths = ros.messages("/av/drone/car/path", "nav_msgs/msg/Path")
        assert paths and paths[-1].header.frame_id == "map" and len(paths[-1].poses) > 1

        for topic in ("/tf", "/av/map", "/av/drone/car/path"):
            att = ros.attachments(topic)
            seqs = [a[0] for a in att]
            assert seqs == sorted(set(seqs)) and seqs[0] >= 1, (topic, seqs[:10])
            assert len({a[2] for a in att}) == 1 and len(att[0][2]) == 16
        assert len({ros.attachments(t)[0][2] for t in ("/tf", "/av/map", "/av/drone/car/path")}) == 3

        pubs = {t["topic"]: t for t in tokens if t["kind"] == "MP" and t["node"] == "aerotwin"}
        (node_tok,) = [t for t in tokens if t["kind"] == "NN" and t["node"] == "aerotwin"]
        want = {"/av/map": ("sensor_msgs/msg/PointCloud2", rz.TRANSIENT_LOCAL, 1),
                "/av/map/points": ("sensor_msgs/msg/PointCloud2", rz.VOLATILE, 10),
                "/tf": ("tf2_msgs/msg/TFMessage", rz.VOLATILE, 100),
                "/tf_static": ("tf2_msgs/msg/TFMessage", rz.TRANSIENT_LOCAL, 1),
                "/av/drone/car/path": ("nav_msgs/msg/Path", rz.VOLATILE, 10)}
        assert set(want) <= set(pubs), sorted(pubs)
        for topic, (msgtype, durability, depth) in want.items():
            t = pubs[topic]
            assert (ros_type(t["type"]), t["hash"], t["durability"], t["depth"], t["reliability"]) == (
                msgtype, HASH[msgtype], durability, depth, rz.RELIABLE), t
            assert (t["zid"], t["nid"], t["namespace"]) == (node_tok["zid"], node_tok["nid"], "/")
        assert len({t["id"] for t in pubs.values()}) == len(pubs)  # one entity id each
    finally:
        ros.close()


# ---------------------------------------------------------------- several fleets: one bridge, a tree per fleet

def _put_when_matched(session, key: str, payload: bytes) -> None:
    pub = session.declare_publisher(key)
    wait_for(lambda: pub.matching_status.matching, timeout=60, what=f"a subscriber of {key}")
    pub.put(payload)
    pub.undeclare()


def test_one_bridge_serves_two_fleets_without_their_frames_colliding(zenoh_router, proc_guard):
    """`aerotwin foxglove --fleet a --fleet b --ros2`: each fleet's map and its drone d0 (the same drone name in
    both) come out in a tree of its own, a/map -> a/drone/d0 and b/map -> b/drone/d0, and each fleet's /x/map is
    exactly the points put on that fleet's map/points (rosbags' decode)."""
    rng = np.random.default_rng(7)
    geo = (40.46, -79.95, 230.0)
    pts = {f: rng.uniform(-50, 50, (n, 3)).astype(np.float32) for f, n in (("a", 3000), ("b", 5000))}
    pose = {"a": (np.array([1.0, 2.0, 30.0]), np.array([0.0, 0.1, 0.5])),
            "b": (np.array([-4.0, 7.0, 25.0]), np.array([0.05, 0.0, -1.2]))}
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin", "foxglove", "--ros2", "--no-websocket",
                                        "--fleet", "a", "--fleet", "b", "--no-query-cloud", "--ros-map-period", "0.5",
                                        *bus_argv(zenoh_router), "--instance", "two"], cwd=REPO))
    ros = RosSide(zenoh_router)
    try:
        ros.volatile("/tf", TYPES["/tf"])
        for f in ("a", "b"):
            ros.transient_local(f"/{f}/map", "sensor_msgs/msg/PointCloud2")
        for f in ("a", "b"):
            p = pts[f]
            _put_when_matched(ros.s, keys.map_points(f), MapPoints(t=1.0, seq=0, drone="d0", points=p,
                                                                  sensor_origins=p, geo_zero=geo).encode())
            xyz, rpy = pose[f]
            tel = Telemetry(t=2.0, seq=0, times=np.array([2.0]), position=xyz[None], attitude=rpy[None],
                            velocity=np.zeros((1, 3)), geo_zero=geo)
            _put_when_matched(ros.s, keys.telemetry(f, "d0"), tel.encode())

        def both():
            return all(ros.messages(f"/{f}/map", "sensor_msgs/msg/PointCloud2") for f in ("a", "b")) and \
                {t.transforms[0].child_frame_id for t in ros.messages("/tf", TYPES["/tf"])} >= {"a/drone/d0",
                                                                                              "b/drone/d0"}
        wait_for(both, timeout=60, what="both fleets' maps and poses")
        for f in ("a", "b"):
            m = ros.messages(f"/{f}/map", "sensor_msgs/msg/PointCloud2")[-1]
            assert m.header.frame_id == f"{f}/map"
            assert np.array_equal(rows_sorted(cloud_xyz(m)), rows_sorted(pts[f]))
        for msg in ros.messages("/tf", TYPES["/tf"]):
            (t,) = msg.transforms
            f = t.child_frame_id.split("/")[0]
            assert (t.header.frame_id, t.child_frame_id) == (f"{f}/map", f"{f}/drone/d0")
            xyz, rpy = pose[f]
            q = t.transform.rotation
            assert np.allclose(quat_matrix((q.x, q.y, q.z, q.w)), rotation_zyx(rpy), atol=1e-9)
            assert np.allclose([t.transform.translation.x, t.transform.translation.y, t.transform.translation.z], xyz)
    finally:
        ros.close()


def test_bad_ros_flags_are_one_line_and_exit_2(tmp_path):
    for argv, what in ((["--no-websocket"], "serves nothing"), (["--fleet", "a/b"], "--fleet")):
        r = subprocess.run([sys.executable, "-m", "aerotwin", "foxglove", "--no-multicast-scouting", *argv],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and (" ERROR " in ln or "error:" in ln)]
        assert r.returncode == 2 and len(lines) == 1 and what in lines[0], r.stderr[-1500:]
